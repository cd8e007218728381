"""gRPC adapter (grpc.aio): the typed servicer, one converter, one error mapping.

``nhuman.v1.Predictor``: ``Predict``, ``StreamPredict``, ``GetModel``, plus the standard
health service (``grpc.health.v1``: SERVING once the model is ready, NOT_SERVING while
loading or draining) and server reflection. Message size limits and the concurrent-RPC
limit come from the settings; a call's deadline caps its wait in the batcher.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

import grpc
import numpy as np
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from model.graph import Agent
from service.auth import ApiKeys, api_keys
from service.errors import (
    DeadlineExceeded,
    InvalidInput,
    ModelFailure,
    Overloaded,
    PayloadTooLarge,
    ServiceError,
    ShuttingDown,
    Unavailable,
)
from service.gen.nhuman.v1 import predictor_pb2 as pb
from service.gen.nhuman.v1 import predictor_pb2_grpc as pb_grpc
from service.predictor import LARGE_ANSWER, Prediction, Predictor, Query
from service.settings import Settings

log = logging.getLogger(__name__)

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Predictor"].full_name  # "nhuman.v1.Predictor"

# The one mapping of the error tree to gRPC status codes (most specific class first).
GRPC_CODE: dict[type[ServiceError], grpc.StatusCode] = {
    InvalidInput: grpc.StatusCode.INVALID_ARGUMENT,
    PayloadTooLarge: grpc.StatusCode.RESOURCE_EXHAUSTED,
    Overloaded: grpc.StatusCode.RESOURCE_EXHAUSTED,
    Unavailable: grpc.StatusCode.UNAVAILABLE,
    DeadlineExceeded: grpc.StatusCode.DEADLINE_EXCEEDED,
    ModelFailure: grpc.StatusCode.INTERNAL,
    ServiceError: grpc.StatusCode.INTERNAL,
}


def grpc_code(error: ServiceError) -> grpc.StatusCode:
    for cls in type(error).__mro__:
        if cls in GRPC_CODE:
            return GRPC_CODE[cls]
    return grpc.StatusCode.INTERNAL


def _service_error(exc: Exception) -> ServiceError:
    """Anything a handler raised, as a ServiceError (unexpected ones become INTERNAL, logged)."""
    if isinstance(exc, ServiceError):
        return exc
    log.exception("unexpected error in a gRPC handler")
    return ServiceError(f"internal error: {type(exc).__name__}")


# Conversion --------------------------------------------------------------------------


class Undecodable:
    """Bytes that are not a valid message of the RPC's request type, handed to the servicer in
    place of the message so that it answers INVALID_ARGUMENT like any bad input (gRPC's own
    failed deserialization answers UNKNOWN and ends a whole stream). It stands in for a
    ``StreamPredictRequest`` too: its ``request_id`` is empty and it is its own ``request``."""

    request_id = ""

    def __init__(self, type_name: str, error: Exception) -> None:
        reason = str(error).rpartition(": ")[2] or type(error).__name__
        self.error = InvalidInput("request", f"cannot decode the {type_name} message: {reason}")

    @property
    def request(self) -> Undecodable:
        return self


def lenient(message_type: Any) -> Callable[[bytes], Any]:
    """A request deserializer that returns an `Undecodable` where ``FromString`` would raise."""
    name = message_type.DESCRIPTOR.full_name

    def decode(data: bytes) -> Any:
        try:
            return message_type.FromString(data)
        except DecodeError as exc:
            return Undecodable(name, exc)

    return decode


def _points(points: Any) -> np.ndarray:
    return np.array([(p.x, p.y) for p in points], dtype=np.float64).reshape(-1, 2)


def to_query(request: pb.PredictRequest | Undecodable) -> Query:
    if isinstance(request, Undecodable):
        raise request.error
    agents = [Agent(a.id, a.type, _points(a.history)) for a in request.agents]
    has_cond = request.HasField("conditioning")
    cond = request.conditioning
    if request.output not in (pb.OUTPUT_UNSPECIFIED, pb.OUTPUT_SAMPLES, pb.OUTPUT_MOST_LIKELY):
        raise InvalidInput("output", f"unknown output {request.output}; use OUTPUT_SAMPLES or OUTPUT_MOST_LIKELY")
    return Query(
        agents=agents,
        dt=request.dt if request.HasField("dt") else None,
        conditioning_agent=cond.agent_id if has_cond else None,
        plans=[_points(p.points) for p in cond.plans] if has_cond else (),
        horizon=request.horizon if request.HasField("horizon") else None,
        num_samples=request.num_samples if request.HasField("num_samples") else None,
        most_likely=request.output == pb.OUTPUT_MOST_LIKELY,
        seed=request.seed if request.HasField("seed") else None,
    )


def _varint(value: int) -> bytes:
    out = bytearray()
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


_SAMPLES_KEY = _varint(pb.AgentPrediction.DESCRIPTOR.fields_by_name["samples"].number << 3 | 2)  # length-delimited


def packed_samples(samples: np.ndarray) -> bytes:
    """``AgentPrediction.samples`` in protobuf's wire format (a packed repeated float: the
    key, the byte length, little-endian float32s), from the array's bytes. Merged into a
    message this is what ``samples=array.ravel().tolist()`` sets, without a Python float per
    value, on the event loop."""
    data = np.ascontiguousarray(samples, dtype="<f4").tobytes()
    return _SAMPLES_KEY + _varint(len(data)) + data


def from_prediction(prediction: Prediction, model: dict[str, Any]) -> pb.PredictResponse:
    t = prediction.timing
    out = pb.PredictResponse(
        model=pb.ModelRef(**model),
        edges=[pb.Edge(a=a, b=b) for a, b in prediction.scene.edges],
        seed=prediction.seed,
        timing=pb.Timing(queue_ms=t.queue_ms, model_ms=t.model_ms, batch_size=t.batch_size, total_ms=t.total_ms),
    )
    for p in prediction.scene.predictions:
        samples = p.samples
        entry = pb.AgentPrediction(
            agent_id=p.agent_id,
            num_samples=samples.shape[0],
            horizon=samples.shape[1],
            latent=p.latent.tolist(),
        )
        entry.MergeFromString(packed_samples(samples))
        if p.plan_index is not None:
            entry.plan_index = p.plan_index
        out.predictions.append(entry)
    return out


def model_info(info: dict[str, Any]) -> pb.ModelInfo:
    return pb.ModelInfo(**{**info, "limits": pb.Limits(**info["limits"])})


# The servicer ------------------------------------------------------------------------


class PredictorServicer(pb_grpc.PredictorServicer):
    def __init__(self, settings: Settings, predictor: Predictor) -> None:
        self.settings = settings
        self.predictor = predictor
        self.metrics = predictor.metrics
        self._streams = 0  # StreamPredict calls open now

    async def _predict(self, request: pb.PredictRequest, context: grpc.aio.ServicerContext) -> pb.PredictResponse:
        """Raises ServiceError; the callers map it."""
        received = time.monotonic()
        remaining = context.time_remaining()
        if remaining is not None and remaining <= 0:
            raise DeadlineExceeded("deadline exceeded before the request was queued")
        prediction = await self.predictor.predict(to_query(request), timeout=remaining, received=received)
        if prediction.values > LARGE_ANSWER:
            return await asyncio.to_thread(from_prediction, prediction, self.predictor.model_ref())
        return from_prediction(prediction, self.predictor.model_ref())

    async def Predict(self, request: pb.PredictRequest, context: grpc.aio.ServicerContext) -> pb.PredictResponse:
        started = time.monotonic()
        try:
            response = await self._predict(request, context)
        except asyncio.CancelledError:  # the client cancelled or went away: its queued work is dropped
            self.metrics.observe_request("grpc", "CANCELLED", time.monotonic() - started)
            raise
        except Exception as exc:
            error = _service_error(exc)
            code = grpc_code(error)
            self.metrics.observe_request("grpc", code.name, time.monotonic() - started)
            await context.abort(code, error.message)
        self.metrics.observe_request("grpc", "OK", time.monotonic() - started)
        return response

    async def _answer(
        self, message: pb.StreamPredictRequest, context: grpc.aio.ServicerContext
    ) -> pb.StreamPredictResponse:
        started = time.monotonic()
        try:
            response = await self._predict(message.request, context)
        except asyncio.CancelledError:  # the stream ended early: its queued snapshots are dropped
            self.metrics.observe_request("grpc_stream", "CANCELLED", time.monotonic() - started)
            raise
        except Exception as exc:
            error = _service_error(exc)
            code = grpc_code(error)
            self.metrics.observe_request("grpc_stream", code.name, time.monotonic() - started)
            if isinstance(error, ShuttingDown):
                raise error from None  # ends the stream: the client reconnects elsewhere
            answer = pb.Error(code=code.name, message=error.message)
            return pb.StreamPredictResponse(request_id=message.request_id, error=answer)
        self.metrics.observe_request("grpc_stream", "OK", time.monotonic() - started)
        return pb.StreamPredictResponse(request_id=message.request_id, prediction=response)

    async def StreamPredict(
        self, request_iterator: AsyncIterator[pb.StreamPredictRequest], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[pb.StreamPredictResponse]:
        """Requests are read ahead (up to stream_max_in_flight) so one stream's snapshots can
        share a batch; answers go out strictly in request order. A bad snapshot gets an error
        answer and the stream goes on; once the server drains (SIGTERM), the next snapshot
        ends the stream with UNAVAILABLE, after the answers already being computed."""
        limit = self.settings.grpc_max_streams
        if self._streams >= limit:
            self.metrics.observe_request("grpc_stream", "RESOURCE_EXHAUSTED", 0.0)
            await context.abort(
                grpc.StatusCode.RESOURCE_EXHAUSTED, f"too many open streams: at most {limit} at once; retry later"
            )
        self._streams += 1
        try:
            async for response in self._stream(request_iterator, context):
                yield response
        finally:
            self._streams -= 1

    async def _stream(
        self, request_iterator: AsyncIterator[pb.StreamPredictRequest], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[pb.StreamPredictResponse]:
        window = asyncio.Semaphore(self.settings.stream_max_in_flight)
        answers: asyncio.Queue[asyncio.Task | None] = asyncio.Queue()

        async def read() -> None:
            try:
                async for message in request_iterator:
                    await window.acquire()
                    answers.put_nowait(asyncio.ensure_future(self._answer(message, context)))
            finally:
                answers.put_nowait(None)

        reader = asyncio.ensure_future(read())
        task: asyncio.Task | None = None
        try:
            while (task := await answers.get()) is not None:
                try:
                    response = await task
                except ShuttingDown as exc:
                    await context.abort(grpc.StatusCode.UNAVAILABLE, exc.message)
                window.release()
                yield response
            await reader  # re-raises a failed read
        finally:
            reader.cancel()
            if task is not None:  # the answer awaited when the stream ended: closing the generator
                task.cancel()  # (GeneratorExit at the await) does not cancel it, so its request would run
            while not answers.empty():
                task = answers.get_nowait()
                if task is not None:
                    task.cancel()

    async def GetModel(self, request: pb.GetModelRequest, context: grpc.aio.ServicerContext) -> pb.ModelInfo:
        try:
            return model_info(self.predictor.info())
        except ServiceError as exc:
            await context.abort(grpc_code(exc), exc.message)


def add_servicer(servicer: PredictorServicer, server: grpc.aio.Server) -> None:
    """What ``pb_grpc.add_PredictorServicer_to_server`` does, with `lenient` request decoding."""
    handlers = {
        "Predict": grpc.unary_unary_rpc_method_handler(
            servicer.Predict,
            request_deserializer=lenient(pb.PredictRequest),
            response_serializer=pb.PredictResponse.SerializeToString,
        ),
        "StreamPredict": grpc.stream_stream_rpc_method_handler(
            servicer.StreamPredict,
            request_deserializer=lenient(pb.StreamPredictRequest),
            response_serializer=pb.StreamPredictResponse.SerializeToString,
        ),
        "GetModel": grpc.unary_unary_rpc_method_handler(
            servicer.GetModel,
            request_deserializer=lenient(pb.GetModelRequest),
            response_serializer=pb.ModelInfo.SerializeToString,
        ),
    }
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE_NAME, handlers),))
    server.add_registered_method_handlers(SERVICE_NAME, handlers)


class ApiKeyInterceptor(grpc.aio.ServerInterceptor):
    """``nhuman.v1.Predictor`` calls need the metadata ``authorization: Bearer <key>``; health and
    reflection stay open. A refused call ends with UNAUTHENTICATED before its handler runs."""

    def __init__(self, keys: ApiKeys, metrics: Any) -> None:
        self._keys = keys
        self._metrics = metrics
        self._prefix = f"/{SERVICE_NAME}/"

    async def intercept_service(self, continuation: Any, details: grpc.HandlerCallDetails) -> Any:
        handler = await continuation(details)
        if handler is None or not details.method.startswith(self._prefix):
            return handler
        metadata = {k: v for k, v in (details.invocation_metadata or ()) if isinstance(v, str)}
        why = self._keys.check(metadata.get("authorization"))
        if why is None:
            return handler
        transport = "grpc_stream" if handler.request_streaming else "grpc"
        self._metrics.observe_request(transport, "UNAUTHENTICATED", 0.0)
        return _refusal(handler, why)


def _refusal(handler: grpc.RpcMethodHandler, message: str) -> grpc.RpcMethodHandler:
    """A handler of the same kind as ``handler`` that ends the call with UNAUTHENTICATED."""

    async def refuse(request: Any, context: grpc.aio.ServicerContext) -> None:
        await context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

    codec = {"request_deserializer": handler.request_deserializer, "response_serializer": handler.response_serializer}
    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(refuse, **codec)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(refuse, **codec)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(refuse, **codec)
    return grpc.unary_unary_rpc_method_handler(refuse, **codec)


def create_grpc_server(settings: Settings, predictor: Predictor) -> tuple[grpc.aio.Server, health.aio.HealthServicer]:
    """An unstarted grpc.aio server with the predictor, health and reflection services (and the
    API key check when keys are configured; raises `service.auth.ConfigError` if they cannot be used)."""
    keys = api_keys(settings)
    server = grpc.aio.server(
        interceptors=[ApiKeyInterceptor(keys, predictor.metrics)] if keys is not None else None,
        options=[
            ("grpc.max_receive_message_length", settings.grpc_max_receive_bytes),
            ("grpc.max_send_message_length", settings.grpc_max_send_bytes),
            ("grpc.so_reuseport", 0),
        ],
        maximum_concurrent_rpcs=settings.grpc_max_concurrent_rpcs,
    )
    add_servicer(PredictorServicer(settings, predictor), server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME), server
    )
    return server, health_servicer


async def set_serving(health_servicer: health.aio.HealthServicer, serving: bool) -> None:
    status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
    for name in ("", SERVICE_NAME):
        await health_servicer.set(name, status)
