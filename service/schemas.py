"""HTTP wire schemas (pydantic): the JSON of the wire contract, apart from domain types.

Requests are parsed strictly (no string-to-number coercion, unknown fields rejected)
but only STRUCTURALLY here; every semantic check (dt, limits, types, NaN, plan length,
duplicate ids...) is the predictor's, so that HTTP and gRPC give the same messages.
Responses are documented here for OpenAPI but encoded straight from numpy by orjson.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field

_STRICT = ConfigDict(strict=True, extra="forbid")

Point = tuple[float, float]
MAX_DEADLINE_MS = 2**32 - 1  # the gRPC field is a uint32


def _integral(value: object) -> object:
    """JSON has one kind of number: 7.0 is the integer 7, as JSON Schema (and OpenAPI) counts
    it, so it is taken as 7; 7.5, a string or a boolean is still refused (strict parsing)."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


Integer = Annotated[int, BeforeValidator(_integral)]


class AgentIn(BaseModel):
    model_config = _STRICT

    id: str = Field(description="Unique within the request.")
    type: str = Field(description="Node type, one of the model's node_types (GET /model).", examples=["PEDESTRIAN"])
    history: list[Point] = Field(
        description="Positions [x, y] in metres, oldest first, one every dt seconds, the last at the present."
    )


class ConditioningIn(BaseModel):
    model_config = _STRICT

    agent_id: str = Field(description="Id of the agent the plans belong to (e.g. the robot).")
    plans: list[list[Point]] = Field(
        description="Candidate futures of that agent: each exactly `horizon` positions [x, y] in metres, one every dt."
    )


class PredictRequest(BaseModel):
    model_config = _STRICT

    dt: float = Field(description="Seconds between two history points; must equal the model's.", examples=[0.4])
    agents: list[AgentIn] = Field(description="The people in the scene (and the conditioning agent).")
    conditioning: ConditioningIn | None = Field(None, description="Optional candidate plans of one agent.")
    horizon: Integer | None = Field(None, description="Future steps (of dt seconds) to predict; default: the model's.")
    num_samples: Integer | None = Field(
        None, description="Futures per agent and plan; default 20 (or the server's max_samples, if lower)."
    )
    output: Literal["samples", "most_likely"] = Field(
        "samples", description="`samples`: num_samples draws; `most_likely`: one deterministic future."
    )
    seed: Integer | None = Field(
        None, description="Seed of the random draws; same request and seed, same answer. Default: drawn by the server."
    )
    # The bounds before the integral check: after it (or on the optional field) they reach
    # JSON Schema as bare "ge" / "le", which no validator or generator reads.
    deadline_ms: Annotated[int, Field(ge=0, le=MAX_DEADLINE_MS), BeforeValidator(_integral)] | None = Field(
        None,
        description="Milliseconds the server may take from receiving the request to answering it; past that the "
        "answer is 504 and a request still waiting for the model never runs (0: already expired). Default: "
        "the server's request timeout only.",
    )


class ModelRef(BaseModel):
    name: str
    version: str
    dt: float = Field(description="Seconds between two positions.")
    horizon: int = Field(description="Default future steps.")
    node_types: list[str]


class AgentPredictionOut(BaseModel):
    agent_id: str
    plan_index: int | None = Field(description="Index into conditioning.plans; null when unconditioned.")
    samples: list[list[Point]] = Field(description="[S][H][2] future positions in metres (world frame).")
    latent: list[int] = Field(description="[S] joint latent index z of each future.")


class TimingOut(BaseModel):
    queue_ms: float = Field(description="Milliseconds waiting for a batch.")
    model_ms: float = Field(description="Milliseconds of the model call that served the request.")
    batch_size: int = Field(description="Requests in that model call.")
    total_ms: float = Field(description="Milliseconds from receipt to answer (JSON encoding excluded).")


class PredictResponse(BaseModel):
    model: ModelRef
    edges: list[tuple[str, str]] = Field(description="Undirected edges of the graph: pairs of agent ids.")
    predictions: list[AgentPredictionOut] = Field(description="One per non-conditioning agent per plan.")
    seed: int = Field(description="The seed used: the request's, or the one the server drew.")
    timing: TimingOut


class Limits(BaseModel):
    max_agents: int
    max_plans: int
    max_samples: int
    max_horizon: int
    max_history_points: int
    max_output_points: int


class ModelInfo(BaseModel):
    name: str
    version: str
    dt: float = Field(description="Seconds between two positions.")
    horizon: int = Field(description="Default future steps.")
    history_length: int = Field(description="History points the model reads, the present included.")
    node_types: list[str]
    edge_radius: float = Field(description="Metres: agents closer than this at the present share an edge.")
    parameters: int
    precision: str = Field(description='The decoder\'s matmul precision: "float32" or "bfloat16".')
    decoder: str = Field(
        description='The code running the decoder\'s loop: "native" (C++), "torchscript" or "compiled" (a .pt2).'
    )
    most_likely: str = Field(
        description='What output most_likely returns: "expected" (the latent values\' mode futures weighted by '
        'p(z|x)) or "argmax" (the most probable value\'s mode future).'
    )
    latent_sampling: str = Field(
        description='How a person\'s samples draw the latent value: "stratified" (in proportion to p(z|x), each '
        'sample still a draw from the model) or "independent".'
    )
    frame: str = Field(
        description='The axes each person is seen in: "world" (the paper\'s) or "heading" (turned to the person\'s '
        "present velocity, so rotation invariant); answers are in world coordinates either way."
    )
    limits: Limits


class ErrorBody(BaseModel):
    """The fields of the gRPC ``nhuman.v1.Error`` with the same values (docs/errors.md)."""

    code: str = Field(description="The kind, as `kind` (kept for older clients).")
    message: str = Field(description="'field: reason' where a field is at fault, else the reason.")
    status: str = Field(description="Canonical gRPC status code name: INVALID_ARGUMENT, UNAVAILABLE...")
    kind: str = Field(description="Stable name: invalid_argument, payload_too_large, overloaded, not_ready...")
    field: str | None = Field(description="Path of the request field at fault, e.g. agents[2].history; else null.")
    reason: str = Field(description="Why, without the field path.")


class Status(BaseModel):
    status: str
    message: str | None = None


# The /predict body as OpenAPI states it ------------------------------------------------

CROSS_FIELD_RULES = (
    "agent ids are unique",
    "conditioning.agent_id is the id of one of the agents",
    "each plan holds exactly `horizon` positions (the model's horizon when the request gives none)",
    "at least one agent besides the conditioning agent",
    "predicted agents x plans x samples (1 for most_likely) x horizon <= limits.max_output_points",
)


def predict_request_schemas(
    limits: Mapping[str, int],
    *,
    max_coordinate: float,
    max_seed: int,
    dt_range: tuple[float, float] | None = None,
    node_types: Sequence[str] | None = None,
) -> dict[str, dict[str, Any]]:
    """JSON Schemas of the ``/predict`` body (``PredictRequest``, ``AgentIn``, ``ConditioningIn``).

    pydantic parses structure only (semantic checks are the predictor's, so both transports
    give one message), so its schema alone is looser than the server. This adds every rule
    the server enforces that JSON Schema can state: the limits of the settings, non-empty
    ids, histories and plan lists, coordinates within +-``max_coordinate``, the seed range,
    and, once the model is loaded, its ``dt`` (``dt_range``, inclusive) and ``node_types``.
    The rules it cannot state are listed in the description (`CROSS_FIELD_RULES`).
    """
    schema = PredictRequest.model_json_schema(ref_template="#/components/schemas/{model}")
    defs = schema.pop("$defs")
    agent, cond = defs["AgentIn"]["properties"], defs["ConditioningIn"]["properties"]
    point = {
        "type": "array",
        "prefixItems": [{"type": "number", "minimum": -max_coordinate, "maximum": max_coordinate}] * 2,
        "minItems": 2,
        "maxItems": 2,
    }
    agent["id"]["minLength"] = 1
    if node_types is not None:
        agent["type"]["enum"] = list(node_types)
    agent["history"].update(items=point, minItems=1, maxItems=limits["max_history_points"])
    cond["agent_id"]["minLength"] = 1
    plan = {"type": "array", "items": point, "minItems": 1, "maxItems": limits["max_horizon"]}
    cond["plans"].update(items=plan, minItems=1, maxItems=limits["max_plans"])
    props = schema["properties"]
    props["agents"].update(minItems=1, maxItems=limits["max_agents"])
    if dt_range is not None:
        props["dt"].update(minimum=dt_range[0], maximum=dt_range[1])
    for name, low, high in (
        ("horizon", 1, limits["max_horizon"]),
        ("num_samples", 1, limits["max_samples"]),
        ("seed", 0, max_seed),
    ):
        integer = next(s for s in props[name]["anyOf"] if s.get("type") == "integer")
        integer.update(minimum=low, maximum=high)
    schema["description"] = (
        "A scene snapshot. Rules beyond this schema (422 if broken): " + "; ".join(CROSS_FIELD_RULES) + "."
    )
    return {"PredictRequest": schema, "AgentIn": defs["AgentIn"], "ConditioningIn": defs["ConditioningIn"]}
