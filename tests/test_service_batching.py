"""Dynamic batching and "same answers everywhere": HTTP, gRPC unary, gRPC stream, the predictor
itself, batched and unbatched all return the same numbers; the queue is bounded."""

from __future__ import annotations

import asyncio
import re
import threading
from collections.abc import Iterator
from pathlib import Path

import grpc
import httpx
import numpy as np
import orjson
import pytest

from model.export import load
from service.gen.nhuman.v1 import predictor_pb2 as pb
from service.gen.nhuman.v1 import predictor_pb2_grpc as pb_grpc
from service.http_app import to_query
from service.predictor import Predictor
from service.settings import Settings
from service.testing import RunningServer, grpc_request, running_server, scene_body


def settings(artifact: Path, **changes: object) -> Settings:
    return Settings(host="127.0.0.1", http_port=0, grpc_port=0, model=artifact, **changes)


@pytest.fixture(scope="module")
def batched(artifact: Path) -> Iterator[RunningServer]:
    # A long wait makes batching certain in a test; the default is 1 ms.
    with running_server(settings(artifact, batch_max_wait_ms=100.0)) as srv:
        yield srv


@pytest.fixture(scope="module")
def unbatched(artifact: Path) -> Iterator[RunningServer]:
    with running_server(settings(artifact, batching=False, warmup=False)) as srv:
        yield srv


def bodies(n: int) -> list[dict]:
    return [scene_body(agents=4, plans=2, horizon=6, num_samples=8, seed=100 + i, rng_seed=i) for i in range(n)]


async def post_all(url: str, payloads: list[dict]) -> list[dict]:
    async with httpx.AsyncClient(base_url=url, timeout=60) as client:
        responses = await asyncio.gather(*(client.post("/predict", json=b) for b in payloads))
    assert all(r.status_code == 200 for r in responses), [r.text for r in responses if r.status_code != 200]
    return [r.json() for r in responses]


def arrays_of_json(body: dict) -> list[tuple[str, int | None, np.ndarray, list[int]]]:
    return [
        (p["agent_id"], p["plan_index"], np.asarray(p["samples"], dtype=np.float32), list(p["latent"]))
        for p in body["predictions"]
    ]


def arrays_of_proto(response: pb.PredictResponse) -> list[tuple[str, int | None, np.ndarray, list[int]]]:
    return [
        (
            p.agent_id,
            p.plan_index if p.HasField("plan_index") else None,
            np.asarray(p.samples, dtype=np.float32).reshape(p.num_samples, p.horizon, 2),
            list(p.latent),
        )
        for p in response.predictions
    ]


def assert_same(a: list, b: list, atol: float = 0.0) -> None:
    """Same agents, plans and latents; samples equal (to ``atol`` metres)."""
    assert len(a) == len(b)
    for (ida, pa, sa, la), (idb, pb_, sb, lb) in zip(a, b, strict=True):
        assert (ida, pa, la) == (idb, pb_, lb)
        np.testing.assert_allclose(sa, sb, rtol=0, atol=atol)


# Batched with other scenes, a scene's numbers agree to float rounding, not bit for bit: BLAS
# picks other kernels for other matrix widths (tests/test_model_network.py).
BATCH_ROUNDING_M = 1e-5


def batch_sizes(metrics_text: str) -> tuple[float, float]:
    """(observations, observations of batch size 1) of nhuman_batch_size."""
    count = float(re.search(r"^nhuman_batch_size_count (\S+)$", metrics_text, re.M).group(1))
    ones = float(re.search(r'^nhuman_batch_size_bucket\{le="1.0"\} (\S+)$', metrics_text, re.M).group(1))
    return count, ones


def test_concurrent_requests_are_really_batched(batched: RunningServer) -> None:
    before = batch_sizes(httpx.get(f"{batched.http_url}/metrics").text)
    answers = asyncio.run(post_all(batched.http_url, bodies(12)))
    count, ones = batch_sizes(httpx.get(f"{batched.http_url}/metrics").text)
    assert count - before[0] < 12, "12 concurrent requests took 12 model calls"
    assert count - ones > before[0] - before[1], "no model call served more than one request"
    assert max(a["timing"]["batch_size"] for a in answers) > 1


def test_batched_and_unbatched_answers_agree(batched: RunningServer, unbatched: RunningServer) -> None:
    payloads = bodies(8)
    together = asyncio.run(post_all(batched.http_url, payloads))
    alone = asyncio.run(post_all(unbatched.http_url, payloads))
    assert max(a["timing"]["batch_size"] for a in alone) == 1
    for x, y in zip(together, alone, strict=True):
        assert x["edges"] == y["edges"]
        assert_same(arrays_of_json(x), arrays_of_json(y), atol=BATCH_ROUNDING_M)


def test_http_grpc_unary_grpc_stream_and_the_predictor_give_the_same_numbers(
    batched: RunningServer, artifact: Path
) -> None:
    body = scene_body(agents=5, plans=3, horizon=7, num_samples=6, seed=42)
    http = httpx.post(f"{batched.http_url}/predict", json=body, timeout=30).json()
    with grpc.insecure_channel(batched.grpc_target) as channel:
        stub = pb_grpc.PredictorStub(channel)
        unary = stub.Predict(grpc_request(body), timeout=30)
        message = pb.StreamPredictRequest(request_id="x", request=grpc_request(body))
        (streamed,) = list(stub.StreamPredict(iter([message]), timeout=30))
    direct = Predictor(settings(artifact, warmup=False))
    direct.load()
    local = direct.predict_now(to_query(orjson.dumps(body)))
    expected = [(p.agent_id, p.plan_index, p.samples, list(p.latent)) for p in local.scene.predictions]
    assert_same(arrays_of_json(http), expected)
    assert_same(arrays_of_proto(unary), expected)
    assert_same(arrays_of_proto(streamed.prediction), expected)
    edges = [list(e) for e in local.scene.edges]
    assert http["edges"] == edges == [[e.a, e.b] for e in unary.edges]
    assert http["seed"] == unary.seed == streamed.prediction.seed == local.seed == 42


def test_most_likely_is_the_same_over_both_transports(batched: RunningServer) -> None:
    body = scene_body(agents=3, plans=2, horizon=5, output="most_likely", seed=None)
    http = httpx.post(f"{batched.http_url}/predict", json=body, timeout=30).json()
    with grpc.insecure_channel(batched.grpc_target) as channel:
        unary = pb_grpc.PredictorStub(channel).Predict(grpc_request(body), timeout=30)
    assert_same(arrays_of_json(http), arrays_of_proto(unary))


# A model that waits at a gate: a fake at the loader seam ------------------------------


class GatedModel:
    """Wraps the real predictor; each call waits for ``gate`` and may be told to fail."""

    def __init__(self, inner, gate: threading.Event) -> None:
        self.inner = inner
        self.gate = gate
        self.entered = threading.Event()
        self.fail_next = False
        self.metadata, self.config = inner.metadata, inner.config

    def __getattr__(self, name: str):  # anything else the predictor asks of a model (precision, ...)
        return getattr(self.inner, name)

    def predict(self, requests, **options):
        self.entered.set()
        if not self.gate.wait(30):
            raise TimeoutError("gate never opened")
        if self.fail_next:
            self.fail_next = False
            raise RuntimeError("injected fault")
        return self.inner.predict(requests, **options)


@pytest.fixture
def gated(artifact: Path) -> Iterator[tuple[RunningServer, GatedModel]]:
    gate = threading.Event()
    holder: list[GatedModel] = []

    def loader(path: Path) -> GatedModel:
        holder.append(GatedModel(load(path), gate))
        return holder[0]

    # One model call at a time: the held call keeps the next requests in the queue.
    s = settings(artifact, warmup=False, queue_max=2, batching=False, request_timeout_s=20, model_concurrency=1)
    with running_server(s, Predictor(s, loader=loader)) as srv:
        try:
            yield srv, holder[0]
        finally:
            gate.set()


def test_a_full_queue_answers_503_and_resource_exhausted_at_once(gated) -> None:
    srv, model = gated
    body = scene_body(agents=2, plans=1, horizon=3, num_samples=2)
    with httpx.Client(base_url=srv.http_url, timeout=30) as client:
        results: list[int] = []

        def send() -> None:
            results.append(client.post("/predict", json=body).status_code)

        threads = [threading.Thread(target=send) for _ in range(3)]
        threads[0].start()
        assert model.entered.wait(10)  # the first request holds the model
        for t in threads[1:]:  # two more fill the queue
            t.start()
        for _ in range(200):
            if srv.predictor._batcher.depth == 2:
                break
            threading.Event().wait(0.01)
        full = client.post("/predict", json=body)
        assert full.status_code == 503 and full.json()["code"] == "overloaded"
        assert full.headers["retry-after"] == "1"
        with grpc.insecure_channel(srv.grpc_target) as channel, pytest.raises(grpc.RpcError) as err:
            pb_grpc.PredictorStub(channel).Predict(grpc_request(body), timeout=10)
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        model.gate.set()
        for t in threads:
            t.join(30)
        assert results == [200, 200, 200]


def test_a_grpc_deadline_ends_a_queued_request_and_the_model_never_sees_it(gated) -> None:
    srv, model = gated
    body = scene_body(agents=2, plans=1, horizon=3, num_samples=2)
    with grpc.insecure_channel(srv.grpc_target) as channel:
        stub = pb_grpc.PredictorStub(channel)
        first = stub.Predict.future(grpc_request(body), timeout=20)
        assert model.entered.wait(10)
        with pytest.raises(grpc.RpcError) as err:
            stub.Predict(grpc_request({**body, "seed": 99}), timeout=0.3)
        assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        model.gate.set()
        assert first.result(timeout=20).seed == 7
    assert srv.predictor._batcher.depth == 0


def test_a_failing_model_call_fails_only_its_batch(gated) -> None:
    srv, model = gated
    model.gate.set()
    model.fail_next = True
    body = scene_body(agents=2, plans=1, horizon=3, num_samples=2)
    failed = httpx.post(f"{srv.http_url}/predict", json=body, timeout=30)
    assert failed.status_code == 500 and failed.json()["code"] == "model_failure"
    assert "injected fault" in failed.json()["message"]
    assert httpx.post(f"{srv.http_url}/predict", json=body, timeout=30).status_code == 200


def test_the_request_timeout_answers_504(artifact: Path) -> None:
    gate = threading.Event()
    s = settings(artifact, warmup=False, request_timeout_s=0.3)
    with running_server(s, Predictor(s, loader=lambda p: GatedModel(load(p), gate))) as srv:
        try:
            r = httpx.post(f"{srv.http_url}/predict", json=scene_body(agents=2, num_samples=2), timeout=30)
            assert r.status_code == 504 and r.json()["code"] == "deadline_exceeded"
        finally:
            gate.set()


def test_the_default_server_runs_two_model_calls_at_once(artifact: Path) -> None:
    """model_concurrency defaults to 2: a second request does not wait for the first's
    model call (each is held inside the model until both are there), and both answer."""
    both = threading.Barrier(2, timeout=20)
    holder: list[GatedModel] = []

    class Paired(GatedModel):
        def predict(self, requests, **options):
            both.wait()  # breaks (and fails the test) unless two calls are inside at once
            return self.inner.predict(requests, **options)

    def loader(path: Path) -> GatedModel:
        holder.append(Paired(load(path), threading.Event()))
        return holder[0]

    s = settings(artifact, warmup=False, batching=False)
    assert s.model_concurrency == 2
    with running_server(s, Predictor(s, loader=loader)) as srv:
        body = scene_body(agents=2, plans=1, horizon=3, num_samples=2)
        results: list[int] = []
        threads = [
            threading.Thread(
                target=lambda: results.append(httpx.post(f"{srv.http_url}/predict", json=body, timeout=30).status_code)
            )
            for _ in range(2)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
    assert results == [200, 200]


def test_a_scene_is_validated_once_on_its_way_through_the_service(artifact: Path, monkeypatch) -> None:
    """`Predictor._prepare` validates field by field before queueing; the model call does not
    validate again (`validated=True`), while a direct `ScenePredictor.predict` still does."""
    import model.graph

    calls: list[int] = []
    real = model.graph.validate_scene

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(model.graph, "validate_scene", counting)
    monkeypatch.setattr("service.predictor.validate_scene", counting)
    predictor = Predictor(settings(artifact, warmup=False))
    predictor.load()
    query = to_query(orjson.dumps(scene_body(agents=3, seed=1)))
    served = predictor.predict_now(query)
    assert len(calls) == 1
    job = predictor.prepare(query)
    calls.clear()
    (direct,) = predictor.model.predict([job.request])
    assert len(calls) == 1  # unvalidated callers are still checked
    np.testing.assert_array_equal(direct.predictions[0].samples, served.scene.predictions[0].samples)
    bad = job.request.scene.agents[0]
    broken = type(job.request)(
        type(job.request.scene)((type(bad)(bad.id, "ROBOT_DOG", bad.history), *job.request.scene.agents[1:]), None),
        num_samples=2,
        horizon=job.horizon,
        seed=1,
    )
    with pytest.raises(model.graph.SceneError, match="unknown node type"):
        predictor.model.predict([broken])


def test_a_jobs_batch_share_counts_its_decoder_rows(artifact):
    """Samples: people x samples; an expected most-likely future decodes every latent value."""
    predictor = Predictor(settings(artifact, warmup=False))
    predictor.load()
    body = scene_body(agents=3, seed=1)  # 3 people and the robot with one plan (not modeled)
    people = 3
    sampled = predictor.prepare(to_query(orjson.dumps({**body, "num_samples": 7})))
    likely = predictor.prepare(to_query(orjson.dumps({**body, "output": "most_likely"})))
    config = predictor.model.config
    assert config.most_likely_latent == "expected"
    assert sampled.cost == people * 7
    assert likely.cost == people * config.num_latents
