"""POST /predict and the probes, against a real server on 127.0.0.1 (port 0)."""

from __future__ import annotations

import copy
import re
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from model import native
from service.settings import Settings
from service.testing import RunningServer, running_server, scene_body


@pytest.fixture(scope="module")
def server(artifact: Path) -> Iterator[RunningServer]:
    settings = Settings(
        host="127.0.0.1", http_port=0, grpc_port=0, model=artifact, max_agents=32, max_body_bytes=64_000
    )
    with running_server(settings) as srv:
        yield srv


@pytest.fixture(scope="module")
def client(server: RunningServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.http_url, timeout=30) as c:
        yield c


def small_body(**changes: object) -> dict:
    body = scene_body(agents=3, plans=2, horizon=4, num_samples=5)
    body.update(changes)
    return body


def test_predict_returns_samples_for_every_agent_and_plan(client: httpx.Client) -> None:
    r = client.post("/predict", json=small_body())
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["model"] == {"name": "test", "version": "0", "dt": 0.4, "horizon": 12, "node_types": ["PEDESTRIAN"]}
    preds = body["predictions"]
    assert [(p["agent_id"], p["plan_index"]) for p in preds] == [(f"p{i}", k) for i in range(3) for k in range(2)]
    for p in preds:
        assert np.asarray(p["samples"]).shape == (5, 4, 2)
        assert len(p["latent"]) == 5 and all(0 <= z < 25 for z in p["latent"])
    assert all(len(e) == 2 for e in body["edges"])
    assert body["seed"] == 7
    assert set(body["timing"]) == {"queue_ms", "model_ms", "batch_size", "total_ms"}
    # The same timing in the Server-Timing header, to the microsecond.
    parts = [re.fullmatch(r'(\w+);(dur=[\d.]+|desc="\d+")', p.strip()) for p in r.headers["server-timing"].split(",")]
    assert all(parts), r.headers["server-timing"]
    header = {m.group(1): m.group(2) for m in parts}
    assert list(header) == ["queue", "model", "total", "batch"]
    for name in ("queue", "model", "total"):
        assert float(header[name].removeprefix("dur=")) == pytest.approx(body["timing"][f"{name}_ms"], abs=1e-3)
    assert header["batch"] == f'desc="{body["timing"]["batch_size"]}"'


def test_predict_most_likely_returns_one_deterministic_future(client: httpx.Client) -> None:
    body = small_body(output="most_likely")
    del body["seed"]
    first, second = (client.post("/predict", json=body).json() for _ in range(2))
    for p in first["predictions"]:
        assert np.asarray(p["samples"]).shape == (1, 4, 2)
    assert first["predictions"] == second["predictions"]


def test_predict_without_conditioning_has_null_plan_index(client: httpx.Client) -> None:
    body = scene_body(agents=2, plans=0, horizon=3, num_samples=2)
    preds = client.post("/predict", json=body).json()["predictions"]
    assert [p["plan_index"] for p in preds] == [None, None, None]  # two people and the robot


def test_predict_with_the_same_seed_gives_the_same_answer(client: httpx.Client) -> None:
    a, b = (client.post("/predict", json=small_body(seed=123)).json() for _ in range(2))
    c = client.post("/predict", json=small_body(seed=124)).json()
    assert a["predictions"] == b["predictions"] and a["edges"] == b["edges"]
    assert a["predictions"] != c["predictions"]


def test_predict_without_a_seed_returns_the_drawn_seed_which_reproduces_the_answer(client: httpx.Client) -> None:
    body = small_body()
    del body["seed"]
    first = client.post("/predict", json=body).json()
    again = client.post("/predict", json={**body, "seed": first["seed"]}).json()
    assert again["predictions"] == first["predictions"]


def test_predict_uses_the_last_points_of_a_long_history(client: httpx.Client) -> None:
    body = scene_body(agents=3, plans=2, horizon=4, num_samples=5, history=10)  # more than the model reads
    longer = copy.deepcopy(body)
    for agent in longer["agents"]:
        agent["history"] = [[50.0, 50.0]] * 30 + agent["history"]
    short, long_ = client.post("/predict", json=body), client.post("/predict", json=longer)
    assert long_.status_code == 200, long_.text
    assert short.json()["predictions"] == long_.json()["predictions"]


def test_predict_accepts_histories_of_different_lengths(client: httpx.Client) -> None:
    body = small_body()
    body["agents"][0]["history"] = body["agents"][0]["history"][-1:]
    body["agents"][1]["history"] = body["agents"][1]["history"][-3:]
    assert client.post("/predict", json=body).status_code == 200


def test_probes_model_metrics_and_docs_answer(client: httpx.Client) -> None:
    assert client.get("/healthz").json() == {"status": "alive"}
    assert client.get("/readyz").json() == {"status": "ready"}
    info = client.get("/model").json()
    assert info["dt"] == 0.4 and info["horizon"] == 12 and info["node_types"] == ["PEDESTRIAN"]
    assert info["limits"]["max_agents"] == 32 and info["parameters"] > 0
    assert info["decoder"] == ("native" if native.available() else "torchscript")  # decoder=auto
    assert info["most_likely"] == "expected" and info["frame"] == "world"
    client.post("/predict", json=small_body())
    text = client.get("/metrics").text
    for name in ("nhuman_requests_total", "nhuman_request_seconds_bucket", "nhuman_batch_size_bucket"):
        assert name in text
    assert 'nhuman_requests_total{code="200",transport="http"}' in text
    for name in ("nhuman_queue_depth", "nhuman_model_seconds_count"):
        assert name in text
    assert client.get("/docs").status_code == 200
    schema = client.get("/openapi.json").json()
    assert "PredictRequest" in schema["components"]["schemas"]
    assert "/predict" in schema["paths"]


def _agents(body: dict) -> list:
    return body["agents"]


BAD_INPUTS = [
    # (name, change to a good body, field named in the message, words of the reason)
    ("missing_dt", lambda b: b.pop("dt"), "dt", "Field required"),
    ("missing_agents", lambda b: b.pop("agents"), "agents", "Field required"),
    ("missing_history", lambda b: _agents(b)[0].pop("history"), "agents[0].history", "Field required"),
    ("wrong_dt", lambda b: b.update(dt=0.1), "dt", "must equal the model's dt of 0.4 s"),
    ("empty_scene", lambda b: (b.update(agents=[]), b.pop("conditioning")), "agents", "no agents"),
    ("unknown_type", lambda b: _agents(b)[1].update(type="CAR"), "agents[1].type", "unknown node type 'CAR'"),
    ("duplicate_ids", lambda b: _agents(b)[1].update(id="p0"), "agents[1].id", "duplicate agent id 'p0'"),
    ("unknown_cond_agent", lambda b: b["conditioning"].update(agent_id="ghost"), "conditioning.agent_id", "ghost"),
    ("plan_too_short", lambda b: b["conditioning"]["plans"][1].pop(), "conditioning.plans[1]", "horizon=4"),
    ("zero_point_history", lambda b: _agents(b)[2].update(history=[]), "agents[2].history", "at least 1 point"),
    ("no_plans", lambda b: b["conditioning"].update(plans=[]), "conditioning.plans", "non-empty"),
    ("too_many_samples", lambda b: b.update(num_samples=1001), "num_samples", "between 1 and 1000"),
    ("zero_samples", lambda b: b.update(num_samples=0), "num_samples", "between 1 and 1000"),
    ("horizon_zero", lambda b: b.update(horizon=0), "horizon", "between 1 and 100"),
    (
        "too_many_plans",
        lambda b: b["conditioning"].update(plans=b["conditioning"]["plans"] * 9),
        "conditioning.plans",
        "at most 16",
    ),
    (
        "too_many_agents",
        lambda b: b.update(agents=[{"id": f"a{i}", "type": "PEDESTRIAN", "history": [[i, 0]]} for i in range(33)]),
        "agents",
        "at most 32",
    ),
    ("unknown_output", lambda b: b.update(output="mean"), "output", "'samples' or 'most_likely'"),
    ("string_number", lambda b: b.update(dt="0.4"), "dt", "valid number"),
    ("point_of_three", lambda b: _agents(b)[0]["history"].append([1, 2, 3]), "agents[0].history[8]", "at most 2 items"),
    ("unknown_field", lambda b: b.update(num_sample=3), "num_sample", "Extra inputs"),
    ("negative_seed", lambda b: b.update(seed=-1), "seed", "between 0 and"),
]


@pytest.mark.parametrize(("name", "change", "field", "reason"), BAD_INPUTS, ids=[b[0] for b in BAD_INPUTS])
def test_predict_rejects_bad_input_naming_the_field(client: httpx.Client, name, change, field, reason) -> None:
    body = small_body()
    change(body)
    r = client.post("/predict", json=body)
    assert r.status_code == 422, r.text
    error = r.json()
    assert error["code"] == "invalid_argument"
    assert error["field"] == field, error
    assert reason in error["reason"], error
    assert error["message"] == f"{field}: {error['reason']}"


@pytest.mark.parametrize(
    ("raw", "field", "reason"),
    [
        (b'{"dt": 0.4, "agents": [', "body", "malformed JSON"),
        (b"", "body", "malformed JSON"),
        (b"[1, 2]", "body", "an object"),
        (
            b'{"dt": 0.4, "agents": [{"id": "a", "type": "PEDESTRIAN", "history": [[1, NaN]]}]}',
            "agents[0].history",
            "NaN",
        ),
        (
            b'{"dt": 0.4, "agents": [{"id": "a", "type": "PEDESTRIAN", "history": [[1, 1e999]]}]}',
            "agents[0].history",
            "infinite",
        ),
        (
            b'{"dt": 0.4, "agents": [{"id": "a", "type": "PEDESTRIAN", "history": [[1, Infinity]]}]}',
            "agents[0].history",
            "infinite",
        ),
    ],
    ids=["truncated", "empty", "not_an_object", "nan", "overflow_to_inf", "infinity"],
)
def test_predict_rejects_malformed_json_and_non_finite_numbers(client: httpx.Client, raw, field, reason) -> None:
    r = client.post("/predict", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field and reason in r.json()["reason"], r.json()


def test_predict_rejects_a_body_over_the_size_limit_with_413(client: httpx.Client) -> None:
    body = small_body()
    body["agents"][0]["history"] = [[1.0, 2.0]] * 8000  # ~ 90 kB > 64 kB
    r = client.post("/predict", json=body)
    assert r.status_code == 413, r.text
    assert r.json()["code"] == "payload_too_large"


def test_predict_rejects_an_answer_over_the_output_limit(artifact: Path) -> None:
    settings = Settings(host="127.0.0.1", http_port=0, grpc_port=0, model=artifact, max_output_points=100, warmup=False)
    with running_server(settings) as srv:
        r = httpx.post(f"{srv.http_url}/predict", json=small_body(num_samples=5))  # 3 x 2 x 5 x 4 = 120
        assert r.status_code == 422 and r.json()["field"] == "num_samples", r.text
        assert "more than the limit of 100" in r.json()["reason"]


def test_server_keeps_serving_after_bad_input(client: httpx.Client) -> None:
    for raw in (b"{", b"null", b'{"dt": 0.4}', b"\xff\xfe"):
        assert client.post("/predict", content=raw).status_code == 422
    assert client.post("/predict", json=small_body()).status_code == 200
    assert client.get("/readyz").status_code == 200


def test_unknown_route_and_method_get_json_errors(client: httpx.Client) -> None:
    assert client.get("/nope").status_code == 404
    r = client.get("/predict")
    assert r.status_code == 405 and r.json()["code"] == "http_error"


def test_a_large_answer_is_encoded_and_returned_whole(client: httpx.Client) -> None:
    body = scene_body(agents=10, plans=2, horizon=12, num_samples=500)  # 240,000 values: encoded in a thread
    r = client.post("/predict", json=body)
    assert r.status_code == 200
    preds = r.json()["predictions"]
    assert len(preds) == 20 and np.asarray(preds[-1]["samples"]).shape == (500, 12, 2)


def test_predict_answers_the_same_by_its_direct_route_and_through_fastapis_router() -> None:
    """POST /predict skips FastAPI's routing (the hot path); behind a path prefix (an ASGI
    root_path) it goes through the router. The same handler answers both ways, and the
    router still answers other methods on the path."""
    import asyncio

    from service.http_app import create_app
    from service.predictor import Predictor

    app = create_app(Settings(), Predictor(Settings()))  # not started: every prediction is refused, 503

    async def main() -> list[httpx.Response]:
        direct = httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://nhuman")
        routed = httpx.AsyncClient(transport=httpx.ASGITransport(app=app, root_path="/p"), base_url="http://nhuman")
        async with direct, routed:
            return [
                await direct.post("/predict", json=small_body()),
                await routed.post("/p/predict", json=small_body()),
                await direct.get("/predict"),
            ]

    fast, via_router, wrong_method = asyncio.run(main())
    assert fast.status_code == via_router.status_code == 503
    assert fast.json() == via_router.json() and fast.json()["status"] == "UNAVAILABLE"
    assert wrong_method.status_code == 405


def test_a_heading_frame_model_says_so_and_answers_in_world_coordinates(tmp_path: Path) -> None:
    from clients import GrpcClient
    from model.export import load
    from model.graph import Agent, Conditioning, Scene
    from model.inference import Request
    from service.testing import export_test_model

    path = export_test_model(tmp_path / "heading.pt", seed=4, frame="heading")
    body = small_body(seed=9)
    # float32 as in process (auto would take bfloat16 on a CPU with AVX-512 BF16).
    settings = Settings(host="127.0.0.1", http_port=0, grpc_port=0, model=path, warmup=False, precision="float32")
    with running_server(settings) as server, GrpcClient(server.grpc_target) as grpc_client:
        assert httpx.get(f"{server.http_url}/model").json()["frame"] == "heading"
        assert grpc_client.model().frame == "heading"
        served = httpx.post(f"{server.http_url}/predict", json=body).json()["predictions"]
    # The artifact's own answer in process, turned back to the world's axes there too.
    agents = tuple(Agent(a["id"], a["type"], np.asarray(a["history"], float)) for a in body["agents"])
    cond = body["conditioning"]
    scene = Scene(agents, Conditioning(cond["agent_id"], np.asarray(cond["plans"], float)))
    [local] = load(path).predict([Request(scene, num_samples=body["num_samples"], seed=9, horizon=body["horizon"])])
    expected = {(p.agent_id, p.plan_index): np.asarray(p.samples) for p in local.predictions}
    assert len(served) == len(expected) == 6
    for p in served:
        np.testing.assert_allclose(p["samples"], expected[(p["agent_id"], p["plan_index"])], atol=1e-4)
