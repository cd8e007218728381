"""Fuzzing the HTTP API: schemathesis against the running service's own OpenAPI, and what it found.

The schemathesis run is bounded here (``NHUMAN_FUZZ_EXAMPLES``, default 100 per operation
and phase: a few hundred cases, deterministic); ``benchmarks/fuzz.py`` runs thousands.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from service.settings import Settings
from service.testing import RunningServer, running_server, scene_body
from tests.fuzz_hooks import cross_field
from tests.fuzzing import FUZZ_LIMITS, fuzz_settings, run_schemathesis

OPERATIONS = {"POST /predict", "GET /healthz", "GET /readyz", "GET /model", "GET /metrics"}


@pytest.fixture(scope="module")
def server(artifact: Path) -> Iterator[RunningServer]:
    with running_server(fuzz_settings(artifact)) as srv:
        yield srv


@pytest.fixture(scope="module")
def openapi(server: RunningServer) -> dict:
    return httpx.get(f"{server.http_url}/openapi.json").json()


@pytest.mark.timeout(150)
def test_schemathesis_finds_no_server_error_and_no_schema_violation(server: RunningServer, tmp_path: Path) -> None:
    examples = int(os.environ.get("NHUMAN_FUZZ_EXAMPLES", "100"))
    answered_before = _count(server, "200")
    run = run_schemathesis(server.http_url, max_examples=examples, seed=None, workdir=tmp_path, timeout=140)
    assert run.report, f"no report (exit {run.returncode}):\n{run.output[-4000:]}"
    print(f"schemathesis: {run.generated} cases, {run.failures} failures, per operation {run.per_operation()}")
    assert run.returncode == 0 and run.failures == 0, run.output[-8000:]
    assert set(run.per_operation()) == OPERATIONS
    assert run.generated >= 2 * examples, run.report["test_cases"]
    # The fuzzer got past validation into the model, not only to 422s.
    assert _count(server, "200") - answered_before >= examples // 2
    assert httpx.get(f"{server.http_url}/readyz").status_code == 200


def _count(server: RunningServer, code: str) -> float:
    registry = server.predictor.metrics.registry
    return registry.get_sample_value("nhuman_requests_total", {"transport": "http", "code": code}) or 0.0


def test_openapi_bounds_are_json_schema_keywords(openapi: dict) -> None:
    # pydantic writes a bound it cannot translate as its own "ge" / "le": JSON Schema ignores
    # them, so generators send values the server refuses (a negative deadline_ms, found by fuzzing).
    def stray(node: object, path: str) -> list[str]:
        if isinstance(node, dict):
            here = [f"{path}.{k}" for k in ("ge", "gt", "le", "lt", "multiple_of") if k in node]
            return here + [p for k, v in node.items() for p in stray(v, f"{path}.{k}")]
        if isinstance(node, list):
            return [p for i, v in enumerate(node) for p in stray(v, f"{path}[{i}]")]
        return []

    assert stray(openapi["components"]["schemas"], "schemas") == []


def test_openapi_states_the_limits_and_the_model_the_server_enforces(openapi: dict) -> None:
    components = openapi["components"]["schemas"]
    agent, request = components["AgentIn"]["properties"], components["PredictRequest"]["properties"]
    assert agent["id"]["minLength"] == 1
    assert agent["type"]["enum"] == ["PEDESTRIAN"]
    assert (agent["history"]["minItems"], agent["history"]["maxItems"]) == (1, FUZZ_LIMITS["max_history_points"])
    assert agent["history"]["items"]["prefixItems"][0]["maximum"] == 1e6
    assert (request["agents"]["minItems"], request["agents"]["maxItems"]) == (1, FUZZ_LIMITS["max_agents"])
    assert request["dt"]["minimum"] < 0.4 < request["dt"]["maximum"]
    horizon = next(s for s in request["horizon"]["anyOf"] if s.get("type") == "integer")
    assert (horizon["minimum"], horizon["maximum"]) == (1, FUZZ_LIMITS["max_horizon"])
    deadline = next(s for s in request["deadline_ms"]["anyOf"] if s.get("type") == "integer")
    assert (deadline["minimum"], deadline["maximum"]) == (0, 2**32 - 1)
    plans = components["ConditioningIn"]["properties"]["plans"]
    assert (plans["minItems"], plans["maxItems"]) == (1, FUZZ_LIMITS["max_plans"])
    assert "ids are unique" in components["PredictRequest"]["description"]
    paths = openapi["paths"]
    assert {"200", "413", "422", "500", "503", "504"} <= set(paths["/predict"]["post"]["responses"])
    assert "503" in paths["/model"]["get"]["responses"]
    assert "text/plain" in paths["/metrics"]["get"]["responses"]["200"]["content"]


def test_dt_at_the_bounds_openapi_states_is_accepted_and_just_beyond_refused(
    server: RunningServer, openapi: dict
) -> None:
    dt = openapi["components"]["schemas"]["PredictRequest"]["properties"]["dt"]
    body = scene_body(agents=2, plans=0, horizon=3, num_samples=2)
    cases = [
        (dt["minimum"], 200),
        (dt["maximum"], 200),
        (float(np.nextafter(dt["minimum"], -np.inf)), 422),
        (float(np.nextafter(dt["maximum"], np.inf)), 422),
    ]
    for value, status in cases:
        r = httpx.post(f"{server.http_url}/predict", json={**body, "dt": value})
        assert r.status_code == status, (value, r.text)


def test_integral_numbers_are_integers_as_json_schema_counts_them(server: RunningServer) -> None:
    # Found by schemathesis: `"seed": 1.0` is an integer by the schema, pydantic's strict mode refused it.
    body = scene_body(agents=2, plans=1, horizon=3, num_samples=2, seed=5)
    plain = httpx.post(f"{server.http_url}/predict", json=body).json()
    floats = httpx.post(f"{server.http_url}/predict", json={**body, "seed": 5.0, "horizon": 3.0, "num_samples": 2.0})
    assert floats.status_code == 200, floats.text
    assert floats.json()["predictions"] == plain["predictions"] and floats.json()["seed"] == 5
    for name in ("seed", "horizon", "num_samples"):
        r = httpx.post(f"{server.http_url}/predict", json={**body, name: 2.5})
        assert r.status_code == 422 and r.json()["field"] == name, r.text


def test_a_server_whose_limits_are_below_the_warm_up_scenes_still_gets_ready(artifact: Path) -> None:
    # Found by fuzzing with small limits: warm-up went through the request limits, so
    # NHUMAN_MAX_SAMPLES below 20 (or max_agents below 4) kept the model from ever loading.
    settings = Settings(
        host="127.0.0.1",
        http_port=0,
        grpc_port=0,
        model=artifact,
        max_samples=2,
        max_agents=2,
        max_horizon=3,
    )
    with running_server(settings) as srv:
        assert srv.predictor.ready, srv.predictor.status_message()
        body = scene_body(agents=1, plans=1, horizon=3, num_samples=2)
        assert httpx.post(f"{srv.http_url}/predict", json=body).status_code == 200
        # Without num_samples: the limit, below the usual 20.
        del body["num_samples"]
        r = httpx.post(f"{srv.http_url}/predict", json=body)
        assert r.status_code == 200 and {len(p["samples"]) for p in r.json()["predictions"]} == {2}, r.text
        # Without a horizon: the model's 12, over the limit, and the reason says where it came from.
        del body["horizon"], body["conditioning"]
        r = httpx.post(f"{srv.http_url}/predict", json=body)
        assert r.status_code == 422 and r.json()["field"] == "horizon", r.text
        reason = "must be between 1 and 3, got 12 (the model's horizon, for a request that gives none)"
        assert r.json()["reason"] == reason


@pytest.mark.parametrize(
    ("status", "body", "expected"),
    [
        (422, {"field": "agents[3].id", "reason": "duplicate agent id 'a'"}, True),
        (422, {"field": "conditioning.agent_id", "reason": "no agent has id 'x'"}, True),
        (422, {"field": "conditioning.plans[0]", "reason": "must hold exactly horizon=12 positions, got 3"}, True),
        (422, {"field": "agents", "reason": "the only agent is the conditioning agent; nothing to predict"}, True),
        (
            422,
            {"field": "num_samples", "reason": "the answer would hold 9 positions (a x b), more than the limit of 8"},
            True,
        ),
        (422, {"field": "agents[0].id", "reason": "must not be empty"}, False),
        (422, {"field": "dt", "reason": "must equal the model's dt of 0.4 s, got 0.3"}, False),
        (422, {"field": "num_samples", "reason": "must be between 1 and 16, got 17"}, False),
        (400, {"field": "agents[3].id", "reason": "duplicate agent id 'a'"}, False),
    ],
)
def test_the_custom_check_excuses_only_rules_json_schema_cannot_state(status: int, body: dict, expected: bool) -> None:
    import json

    assert cross_field(status, json.dumps(body)) is expected
