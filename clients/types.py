"""Typed requests and results of the client, with numpy arrays (no torch, no service code).

A `Snapshot` is one scene as the planner sees it: every agent's recent positions and,
optionally, candidate plans of one agent (the robot). A `Prediction` is the answer:
one `AgentPrediction` per predicted agent per plan, each with ``samples`` shaped
(num_samples, horizon, 2) in metres. Both convert to and from the HTTP JSON of the wire
contract (`Snapshot.to_json`, `Prediction.from_json`); the gRPC client converts the
same objects to protobuf messages.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any, Literal

import numpy as np

from clients.errors import Superseded

Output = Literal["samples", "most_likely"]


def _points(values: Any, name: str) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.size == 0:
        return array.reshape(0, 2)
    if array.ndim != 2 or array.shape[1] != 2:
        raise ValueError(f"{name}: expected positions shaped (N, 2), got {array.shape}")
    return array


@dataclass(frozen=True)
class Agent:
    """One person (or the robot): ``history`` is (N, 2) positions in metres, oldest first, one every dt."""

    id: str
    type: str
    history: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "history", _points(self.history, f"agent {self.id!r} history"))


@dataclass(frozen=True)
class Snapshot:
    """A ``/predict`` request: the scene now, and optionally the candidate plans of one agent.

    ``plans`` is a sequence of (horizon, 2) arrays, future positions of ``conditioning_agent``
    one every ``dt`` seconds. ``horizon``, ``num_samples`` and ``seed`` left as None take the
    server's defaults (the seed it drew comes back in `Prediction.seed`). ``deadline_ms``:
    milliseconds the server may take from receiving the snapshot to answering it; past that
    it answers DEADLINE_EXCEEDED / 504 (`clients.errors.Timeout`) without predicting it.
    """

    agents: Sequence[Agent]
    dt: float
    conditioning_agent: str | None = None
    plans: Sequence[np.ndarray] = ()
    horizon: int | None = None
    num_samples: int | None = None
    output: Output = "samples"
    seed: int | None = None
    deadline_ms: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "agents", tuple(self.agents))
        object.__setattr__(self, "plans", tuple(_points(p, f"plans[{i}]") for i, p in enumerate(self.plans)))
        if self.plans and self.conditioning_agent is None:
            raise ValueError("plans: given without a conditioning_agent")

    def replace(self, **changes: Any) -> Snapshot:
        """A copy with some fields changed (``snapshot.replace(seed=3)``)."""
        values = {name: getattr(self, name) for name in self.__dataclass_fields__}
        values.update(changes)
        return Snapshot(**values)

    def to_json(self) -> dict[str, Any]:
        """The JSON body of ``POST /predict`` (field names of the wire contract)."""
        body: dict[str, Any] = {
            "dt": float(self.dt),
            "agents": [{"id": a.id, "type": a.type, "history": a.history.tolist()} for a in self.agents],
            "output": self.output,
        }
        if self.conditioning_agent is not None:
            body["conditioning"] = {"agent_id": self.conditioning_agent, "plans": [p.tolist() for p in self.plans]}
        for name in ("horizon", "num_samples", "seed", "deadline_ms"):
            value = getattr(self, name)
            if value is not None:
                body[name] = int(value)
        return body

    @classmethod
    def from_json(cls, body: Mapping[str, Any]) -> Snapshot:
        """A snapshot from a ``/predict`` JSON body (as in the shipped ``examples/*.json``)."""
        cond = body.get("conditioning") or None
        return cls(
            agents=[Agent(str(a["id"]), str(a["type"]), a["history"]) for a in body["agents"]],
            dt=float(body["dt"]),
            conditioning_agent=None if cond is None else str(cond["agent_id"]),
            plans=() if cond is None else list(cond["plans"]),
            horizon=body.get("horizon"),
            num_samples=body.get("num_samples"),
            output=body.get("output") or "samples",
            seed=body.get("seed"),
            deadline_ms=body.get("deadline_ms"),
        )


def as_snapshot(value: Snapshot | Mapping[str, Any]) -> Snapshot:
    """A `Snapshot` as is, or one parsed from a JSON body."""
    return value if isinstance(value, Snapshot) else Snapshot.from_json(value)


@dataclass(frozen=True)
class ModelRef:
    """Which model answered."""

    name: str
    version: str
    dt: float
    horizon: int
    node_types: tuple[str, ...]


@dataclass(frozen=True)
class Limits:
    """What one request may ask for (``GET /model``)."""

    max_agents: int
    max_plans: int
    max_samples: int
    max_horizon: int
    max_history_points: int
    max_output_points: int


@dataclass(frozen=True)
class ModelInfo:
    """The served model (``GET /model``, gRPC ``GetModel``)."""

    name: str
    version: str
    dt: float
    horizon: int
    history_length: int
    node_types: tuple[str, ...]
    edge_radius: float
    parameters: int
    precision: str  # the decoder's matmul precision: "float32" or "bfloat16"
    limits: Limits
    decoder: str = ""  # the decoder's loop: "native", "torchscript" or "compiled" ("": an older server)
    most_likely: str = ""  # what output "most_likely" returns: "expected" or "argmax" ("": an older server)
    latent_sampling: str = ""  # how samples draw z: "stratified" or "independent" ("": an older server)
    frame: str = ""  # the axes each person is seen in: "world" or "heading" ("": an older server)

    @classmethod
    def from_json(cls, body: Mapping[str, Any]) -> ModelInfo:
        known = {f.name for f in fields(cls)}
        values = {k: v for k, v in body.items() if k in known}  # a newer server may say more
        values["node_types"] = tuple(values["node_types"])
        values["limits"] = Limits(**values["limits"])
        return cls(**values)


@dataclass(frozen=True)
class Timing:
    """Server-side durations in milliseconds."""

    queue_ms: float
    model_ms: float
    batch_size: int
    total_ms: float


@dataclass(frozen=True)
class AgentPrediction:
    """The futures of one agent under one plan.

    ``samples``: (S, H, 2) float64 positions in metres, world frame, at times dt, 2 dt, ...
    ``latent``: (S,) int64 joint latent index z of each sample (the mode it was drawn from).
    ``plan_index``: index into the snapshot's plans, None when unconditioned.
    """

    agent_id: str
    plan_index: int | None
    samples: np.ndarray
    latent: np.ndarray


@dataclass(frozen=True)
class Prediction:
    """The answer to one snapshot."""

    model: ModelRef
    edges: tuple[tuple[str, str], ...]
    predictions: tuple[AgentPrediction, ...]
    seed: int
    timing: Timing
    # The request id on a gRPC stream; None otherwise.
    request_id: str | None = field(default=None, compare=False)

    @property
    def plan_indices(self) -> list[int | None]:
        """The distinct plan indices, in order (``[None]`` when unconditioned)."""
        return list(dict.fromkeys(p.plan_index for p in self.predictions))

    def for_plan(self, plan_index: int | None) -> dict[str, AgentPrediction]:
        """Agent id -> prediction under one plan (``None``: the unconditioned predictions)."""
        return {p.agent_id: p for p in self.predictions if p.plan_index == plan_index}

    def samples(self, plan_index: int | None = None) -> np.ndarray:
        """Every agent's samples under one plan stacked: (A, S, H, 2), agents in response order."""
        chosen = self.for_plan(plan_index)
        if not chosen:
            raise KeyError(f"no predictions for plan_index {plan_index!r}")
        return np.stack([p.samples for p in chosen.values()])

    @classmethod
    def from_json(cls, body: Mapping[str, Any], *, request_id: str | None = None) -> Prediction:
        """A prediction from the JSON of a ``POST /predict`` answer."""
        model = body["model"]
        return cls(
            model=ModelRef(model["name"], model["version"], model["dt"], model["horizon"], tuple(model["node_types"])),
            edges=tuple((a, b) for a, b in body["edges"]),
            predictions=tuple(
                AgentPrediction(
                    agent_id=p["agent_id"],
                    plan_index=p["plan_index"],
                    samples=_samples(p["samples"]),
                    latent=np.asarray(p["latent"], dtype=np.int64),
                )
                for p in body["predictions"]
            ),
            seed=int(body["seed"]),
            timing=Timing(**body["timing"]),
            request_id=request_id,
        )


def _samples(values: Iterable[Any]) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)  # (S, H, 2)
    return array if array.ndim == 3 else np.zeros((len(array), 0, 2))


@dataclass(frozen=True)
class StreamReply:
    """One answer on a gRPC stream: a prediction, or why that one snapshot has none (the stream
    goes on): its error, or, newest first, `clients.errors.Superseded` (a newer snapshot took
    its place; ``superseded`` is true)."""

    request_id: str
    prediction: Prediction | None = None
    error: Exception | None = None

    @property
    def ok(self) -> bool:
        return self.error is None

    @property
    def superseded(self) -> bool:
        return isinstance(self.error, Superseded)

    def result(self) -> Prediction:
        """The prediction, or raise the snapshot's error (a `clients.errors.NhumanError`)."""
        if self.error is not None:
            raise self.error
        assert self.prediction is not None
        return self.prediction
