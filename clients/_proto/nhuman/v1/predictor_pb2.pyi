# Generated from proto/ by `python -m tests.test_clients_proto` (service/protogen.py). Do not edit.
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Output(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    OUTPUT_UNSPECIFIED: _ClassVar[Output]
    OUTPUT_SAMPLES: _ClassVar[Output]
    OUTPUT_MOST_LIKELY: _ClassVar[Output]
OUTPUT_UNSPECIFIED: Output
OUTPUT_SAMPLES: Output
OUTPUT_MOST_LIKELY: Output

class Point(_message.Message):
    __slots__ = ("x", "y")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ...) -> None: ...

class Agent(_message.Message):
    __slots__ = ("id", "type", "history")
    ID_FIELD_NUMBER: _ClassVar[int]
    TYPE_FIELD_NUMBER: _ClassVar[int]
    HISTORY_FIELD_NUMBER: _ClassVar[int]
    id: str
    type: str
    history: _containers.RepeatedCompositeFieldContainer[Point]
    def __init__(self, id: _Optional[str] = ..., type: _Optional[str] = ..., history: _Optional[_Iterable[_Union[Point, _Mapping]]] = ...) -> None: ...

class Plan(_message.Message):
    __slots__ = ("points",)
    POINTS_FIELD_NUMBER: _ClassVar[int]
    points: _containers.RepeatedCompositeFieldContainer[Point]
    def __init__(self, points: _Optional[_Iterable[_Union[Point, _Mapping]]] = ...) -> None: ...

class Conditioning(_message.Message):
    __slots__ = ("agent_id", "plans")
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    PLANS_FIELD_NUMBER: _ClassVar[int]
    agent_id: str
    plans: _containers.RepeatedCompositeFieldContainer[Plan]
    def __init__(self, agent_id: _Optional[str] = ..., plans: _Optional[_Iterable[_Union[Plan, _Mapping]]] = ...) -> None: ...

class PredictRequest(_message.Message):
    __slots__ = ("dt", "agents", "conditioning", "horizon", "num_samples", "output", "seed")
    DT_FIELD_NUMBER: _ClassVar[int]
    AGENTS_FIELD_NUMBER: _ClassVar[int]
    CONDITIONING_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    OUTPUT_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    dt: float
    agents: _containers.RepeatedCompositeFieldContainer[Agent]
    conditioning: Conditioning
    horizon: int
    num_samples: int
    output: Output
    seed: int
    def __init__(self, dt: _Optional[float] = ..., agents: _Optional[_Iterable[_Union[Agent, _Mapping]]] = ..., conditioning: _Optional[_Union[Conditioning, _Mapping]] = ..., horizon: _Optional[int] = ..., num_samples: _Optional[int] = ..., output: _Optional[_Union[Output, str]] = ..., seed: _Optional[int] = ...) -> None: ...

class Edge(_message.Message):
    __slots__ = ("a", "b")
    A_FIELD_NUMBER: _ClassVar[int]
    B_FIELD_NUMBER: _ClassVar[int]
    a: str
    b: str
    def __init__(self, a: _Optional[str] = ..., b: _Optional[str] = ...) -> None: ...

class AgentPrediction(_message.Message):
    __slots__ = ("agent_id", "plan_index", "num_samples", "horizon", "samples", "latent")
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    PLAN_INDEX_FIELD_NUMBER: _ClassVar[int]
    NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    LATENT_FIELD_NUMBER: _ClassVar[int]
    agent_id: str
    plan_index: int
    num_samples: int
    horizon: int
    samples: _containers.RepeatedScalarFieldContainer[float]
    latent: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, agent_id: _Optional[str] = ..., plan_index: _Optional[int] = ..., num_samples: _Optional[int] = ..., horizon: _Optional[int] = ..., samples: _Optional[_Iterable[float]] = ..., latent: _Optional[_Iterable[int]] = ...) -> None: ...

class Timing(_message.Message):
    __slots__ = ("queue_ms", "model_ms", "batch_size", "total_ms")
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    MODEL_MS_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    queue_ms: float
    model_ms: float
    batch_size: int
    total_ms: float
    def __init__(self, queue_ms: _Optional[float] = ..., model_ms: _Optional[float] = ..., batch_size: _Optional[int] = ..., total_ms: _Optional[float] = ...) -> None: ...

class ModelRef(_message.Message):
    __slots__ = ("name", "version", "dt", "horizon", "node_types")
    NAME_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    DT_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    NODE_TYPES_FIELD_NUMBER: _ClassVar[int]
    name: str
    version: str
    dt: float
    horizon: int
    node_types: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, name: _Optional[str] = ..., version: _Optional[str] = ..., dt: _Optional[float] = ..., horizon: _Optional[int] = ..., node_types: _Optional[_Iterable[str]] = ...) -> None: ...

class PredictResponse(_message.Message):
    __slots__ = ("model", "edges", "predictions", "seed", "timing")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    EDGES_FIELD_NUMBER: _ClassVar[int]
    PREDICTIONS_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    TIMING_FIELD_NUMBER: _ClassVar[int]
    model: ModelRef
    edges: _containers.RepeatedCompositeFieldContainer[Edge]
    predictions: _containers.RepeatedCompositeFieldContainer[AgentPrediction]
    seed: int
    timing: Timing
    def __init__(self, model: _Optional[_Union[ModelRef, _Mapping]] = ..., edges: _Optional[_Iterable[_Union[Edge, _Mapping]]] = ..., predictions: _Optional[_Iterable[_Union[AgentPrediction, _Mapping]]] = ..., seed: _Optional[int] = ..., timing: _Optional[_Union[Timing, _Mapping]] = ...) -> None: ...

class StreamPredictRequest(_message.Message):
    __slots__ = ("request_id", "request")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    REQUEST_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    request: PredictRequest
    def __init__(self, request_id: _Optional[str] = ..., request: _Optional[_Union[PredictRequest, _Mapping]] = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("code", "message")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    code: str
    message: str
    def __init__(self, code: _Optional[str] = ..., message: _Optional[str] = ...) -> None: ...

class StreamPredictResponse(_message.Message):
    __slots__ = ("request_id", "prediction", "error")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    PREDICTION_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    prediction: PredictResponse
    error: Error
    def __init__(self, request_id: _Optional[str] = ..., prediction: _Optional[_Union[PredictResponse, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...

class GetModelRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class Limits(_message.Message):
    __slots__ = ("max_agents", "max_plans", "max_samples", "max_horizon", "max_history_points", "max_output_points")
    MAX_AGENTS_FIELD_NUMBER: _ClassVar[int]
    MAX_PLANS_FIELD_NUMBER: _ClassVar[int]
    MAX_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    MAX_HORIZON_FIELD_NUMBER: _ClassVar[int]
    MAX_HISTORY_POINTS_FIELD_NUMBER: _ClassVar[int]
    MAX_OUTPUT_POINTS_FIELD_NUMBER: _ClassVar[int]
    max_agents: int
    max_plans: int
    max_samples: int
    max_horizon: int
    max_history_points: int
    max_output_points: int
    def __init__(self, max_agents: _Optional[int] = ..., max_plans: _Optional[int] = ..., max_samples: _Optional[int] = ..., max_horizon: _Optional[int] = ..., max_history_points: _Optional[int] = ..., max_output_points: _Optional[int] = ...) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("name", "version", "dt", "horizon", "history_length", "node_types", "edge_radius", "parameters", "limits", "precision", "decoder")
    NAME_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    DT_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    HISTORY_LENGTH_FIELD_NUMBER: _ClassVar[int]
    NODE_TYPES_FIELD_NUMBER: _ClassVar[int]
    EDGE_RADIUS_FIELD_NUMBER: _ClassVar[int]
    PARAMETERS_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    PRECISION_FIELD_NUMBER: _ClassVar[int]
    DECODER_FIELD_NUMBER: _ClassVar[int]
    name: str
    version: str
    dt: float
    horizon: int
    history_length: int
    node_types: _containers.RepeatedScalarFieldContainer[str]
    edge_radius: float
    parameters: int
    limits: Limits
    precision: str
    decoder: str
    def __init__(self, name: _Optional[str] = ..., version: _Optional[str] = ..., dt: _Optional[float] = ..., horizon: _Optional[int] = ..., history_length: _Optional[int] = ..., node_types: _Optional[_Iterable[str]] = ..., edge_radius: _Optional[float] = ..., parameters: _Optional[int] = ..., limits: _Optional[_Union[Limits, _Mapping]] = ..., precision: _Optional[str] = ..., decoder: _Optional[str] = ...) -> None: ...
