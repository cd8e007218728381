"""Python clients of the nhuman prediction service (HTTP and gRPC), for planners.

Only httpx, grpcio (with grpcio-status, for the rich error details), protobuf and numpy
are needed: nothing here imports the model, the service or torch.

    from clients import Client, Snapshot, Agent

    with Client("http://127.0.0.1:8000") as client:
        prediction = client.predict(Snapshot(agents=[...], dt=0.4))
"""

from clients.errors import InvalidRequest, NhumanError, ServerError, Superseded, Timeout, Unavailable
from clients.grpc import AsyncGrpcClient, GrpcClient
from clients.http import AsyncClient, Client
from clients.retry import Retry
from clients.types import (
    Agent,
    AgentPrediction,
    Limits,
    ModelInfo,
    ModelRef,
    Prediction,
    Snapshot,
    StreamReply,
    Timing,
)

__all__ = [
    "Agent",
    "AgentPrediction",
    "AsyncClient",
    "AsyncGrpcClient",
    "Client",
    "GrpcClient",
    "InvalidRequest",
    "Limits",
    "ModelInfo",
    "ModelRef",
    "NhumanError",
    "Prediction",
    "Retry",
    "ServerError",
    "Snapshot",
    "StreamReply",
    "Superseded",
    "Timeout",
    "Timing",
    "Unavailable",
]
