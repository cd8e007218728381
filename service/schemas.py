"""HTTP wire schemas (pydantic): the JSON of the wire contract, apart from domain types.

Requests are parsed strictly (no string-to-number coercion, unknown fields rejected)
but only STRUCTURALLY here; every semantic check (dt, limits, types, NaN, plan length,
duplicate ids...) is the predictor's, so that HTTP and gRPC give the same messages.
Responses are documented here for OpenAPI but encoded straight from numpy by orjson.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

_STRICT = ConfigDict(strict=True, extra="forbid")

Point = tuple[float, float]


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
    horizon: int | None = Field(None, description="Future steps (of dt seconds) to predict; default: the model's.")
    num_samples: int | None = Field(None, description="Futures per agent and plan; default 20.")
    output: Literal["samples", "most_likely"] = Field(
        "samples", description="`samples`: num_samples draws; `most_likely`: one deterministic future."
    )
    seed: int | None = Field(
        None, description="Seed of the random draws; same request and seed, same answer. Default: drawn by the server."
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
    limits: Limits


class ErrorBody(BaseModel):
    code: str = Field(description="Stable name: invalid_argument, payload_too_large, overloaded, not_ready...")
    message: str = Field(description="'field: reason' where a field is at fault.")
    field: str | None = None
    reason: str | None = None


class Status(BaseModel):
    status: str
    message: str | None = None
