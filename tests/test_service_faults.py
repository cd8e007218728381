"""Faults: a bad model file, clients that give up, expired deadlines, a model call that fails.

Each test runs a real server on 127.0.0.1 with the model wrapped in
`service.testing.InstrumentedModel` (through the predictor's ``loader`` seam), which
records the seeds of the requests each model call received and can hold calls at a gate
or fail them. "Did the model run it?" is answered by those seeds and by
``nhuman_dropped_requests_total``.
"""

from __future__ import annotations

import logging
import queue
import shutil
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import grpc
import httpx
import orjson
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from pydantic import ValidationError

from service.errors import DeadlineExceeded
from service.gen.nhuman.v1 import predictor_pb2 as pb
from service.gen.nhuman.v1 import predictor_pb2_grpc as pb_grpc
from service.http_app import to_query
from service.integrity import file_sha256, verify_model_file
from service.predictor import Predictor
from service.settings import Settings
from service.testing import (
    InstrumentedModel,
    RunningServer,
    grpc_request,
    running_server,
    scene_body,
    wait_until,
)

ROOT = Path(__file__).resolve().parent.parent


def settings(model: Path, **changes: object) -> Settings:
    values: dict = {"host": "127.0.0.1", "http_port": 0, "grpc_port": 0, "model": model, "warmup": False}
    return Settings(**{**values, **changes})


def body(seed: int, **changes: object) -> dict:
    b = scene_body(agents=3, plans=2, horizon=4, num_samples=5, seed=seed)
    b.update(changes)
    return b


def health(target: str) -> int:
    with grpc.insecure_channel(target) as channel:
        return health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=5).status


def with_card(artifact: Path, folder: Path) -> Path:
    """A copy of ``artifact`` with a model card next to it stating its sha256."""
    model = folder / "card.pt"
    shutil.copyfile(artifact, model)
    (folder / "card.md").write_text(f"# card\n\n| | |\n|---|---|\n| sha256 | `{file_sha256(model)}` |\n")
    return model


# A missing, truncated or tampered model file ------------------------------------------


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _flip_one_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0x01
    path.write_bytes(bytes(data))


BAD_FILES = [
    ("missing", lambda p: p.unlink(), "does not exist"),
    ("truncated", _truncate, "the file is truncated, corrupt or not the expected artifact"),
    ("one_flipped_byte", _flip_one_byte, "the file is truncated, corrupt or not the expected artifact"),
]


@pytest.mark.parametrize(("name", "damage", "reason"), BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_a_bad_model_file_is_never_ready_and_every_interface_says_why(
    artifact: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture, name, damage, reason
) -> None:
    model = with_card(artifact, tmp_path)
    damage(model)
    caplog.set_level(logging.INFO, logger="service")
    with running_server(settings(model)) as srv:
        assert srv.predictor.state == "failed"  # terminal: the service never retries a bad file
        for _ in range(3):
            r = httpx.get(f"{srv.http_url}/readyz")
            assert r.status_code == 503 and r.json()["status"] == "failed"
            assert reason in r.json()["message"] and "card.pt" in r.json()["message"]
        assert health(srv.grpc_target) == health_pb2.HealthCheckResponse.NOT_SERVING
        p = httpx.post(f"{srv.http_url}/predict", json=body(1))
        assert p.status_code == 503 and p.json()["code"] == "not_ready"
        assert p.json()["message"].startswith("model failed to load: ") and reason in p.json()["message"]
        with grpc.insecure_channel(srv.grpc_target) as channel, pytest.raises(grpc.RpcError) as err:
            pb_grpc.PredictorStub(channel).Predict(grpc_request(body(1)), timeout=5)
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE and reason in err.value.details()
        assert httpx.get(f"{srv.http_url}/healthz").status_code == 200  # alive, so the operator can look
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert any("failed to load" in m and reason in m for m in errors), errors


def test_a_model_file_matching_its_card_loads_and_the_log_says_verified(
    artifact: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    model = with_card(artifact, tmp_path)
    caplog.set_level(logging.INFO, logger="service")
    with running_server(settings(model)) as srv:
        assert httpx.get(f"{srv.http_url}/readyz").status_code == 200
        assert httpx.post(f"{srv.http_url}/predict", json=body(1)).status_code == 200
    digest = file_sha256(model)
    assert any(f"verified: sha256 {digest} matches model card" in r.getMessage() for r in caplog.records)


def test_a_correct_configured_sha256_loads_a_model_without_a_card(
    artifact: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="service")
    digest = file_sha256(artifact)
    with running_server(settings(artifact, model_sha256=digest.upper())) as srv:  # any case
        assert httpx.get(f"{srv.http_url}/readyz").status_code == 200
    assert any("matches NHUMAN_MODEL_SHA256" in r.getMessage() for r in caplog.records)


def test_a_wrong_configured_sha256_refuses_even_a_file_that_matches_its_card(artifact: Path, tmp_path: Path) -> None:
    model = with_card(artifact, tmp_path)  # the configured value wins over the card
    with running_server(settings(model, model_sha256="0" * 64)) as srv:
        r = httpx.get(f"{srv.http_url}/readyz")
        assert r.status_code == 503 and "NHUMAN_MODEL_SHA256 expects 0000" in r.json()["message"]


def test_a_model_nothing_can_verify_loads_with_a_warning_unless_verification_is_required(
    artifact: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="service")
    with running_server(settings(artifact)) as srv:
        assert httpx.get(f"{srv.http_url}/readyz").status_code == 200
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("is NOT verified" in m and file_sha256(artifact) in m for m in warnings), warnings
    with running_server(settings(artifact, model_require_sha256=True)) as srv:
        r = httpx.get(f"{srv.http_url}/readyz")
        assert r.status_code == 503 and "cannot be verified" in r.json()["message"]


def test_the_shipped_models_match_their_cards() -> None:
    shipped = sorted((ROOT / "model" / "artifacts").rglob("*.pt"))
    assert len(shipped) >= 2
    for model in shipped:
        assert verify_model_file(model, required=True).source is not None, model


def test_a_malformed_configured_sha256_is_a_bad_setting(artifact: Path) -> None:
    for value in ("abc", "g" * 64, "0" * 63):
        with pytest.raises(ValidationError, match="model_sha256"):
            settings(artifact, model_sha256=value)


# Clients that give up, deadlines, a failing batch: a server whose model we hold ---------


@pytest.fixture(scope="module")
def held(artifact: Path) -> Iterator[tuple[RunningServer, InstrumentedModel]]:
    model = InstrumentedModel(fail=_poison)
    # One model call at a time: a held call keeps the next requests in the queue.
    s = settings(artifact, batch_max_wait_ms=20.0, request_timeout_s=60.0, model_concurrency=1)
    with running_server(s, Predictor(s, loader=model.load)) as srv:
        yield srv, model


POISON = 666  # a request with this seed makes its model call raise


def _poison(requests) -> BaseException | None:
    if any(int(r.seed) == POISON for r in requests):
        return RuntimeError("injected fault: the model call raised")
    return None


def _sample(srv: RunningServer, name: str, **labels: str) -> float:
    return srv.predictor.metrics.registry.get_sample_value(name, labels) or 0.0


def _dropped(srv: RunningServer, reason: str) -> float:
    return _sample(srv, "nhuman_dropped_requests_total", reason=reason)


def _depth(srv: RunningServer) -> float:
    return _sample(srv, "nhuman_queue_depth")


class Held:
    """Hold the model with one blocker request (seed 1, over HTTP); release on exit."""

    def __init__(self, srv: RunningServer, model: InstrumentedModel) -> None:
        self.srv, self.model = srv, model
        self.results: queue.Queue = queue.Queue()

    def __enter__(self) -> Held:
        self.model.gate.clear()
        self.blocker = threading.Thread(target=self._post, args=(body(1),))
        self.blocker.start()
        wait_until(self.model.waiting.is_set)
        return self

    def _post(self, payload: dict) -> None:
        self.results.put(httpx.post(f"{self.srv.http_url}/predict", json=payload, timeout=60))

    def post(self, payload: dict) -> threading.Thread:
        t = threading.Thread(target=self._post, args=(payload,))
        t.start()
        return t

    def __exit__(self, *exc: object) -> None:
        self.model.gate.set()
        self.blocker.join(60)


def _raw_post(srv: RunningServer, payload: dict) -> socket.socket:
    """A whole POST /predict sent on a socket of our own, left open (we close it to disconnect)."""
    data = orjson.dumps(payload)
    sock = socket.create_connection((srv.server.settings.host, srv.server.http_port), timeout=10)
    head = f"POST /predict HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {len(data)}\r\n\r\n"
    sock.sendall(head.encode() + data)
    return sock


def _ran(model: InstrumentedModel, seeds: set[int]) -> set[int]:
    return {seed for call in model.seeds for seed in call} & seeds


def test_http_clients_that_disconnect_while_queued_never_reach_the_model(held) -> None:
    srv, model = held
    before = _dropped(srv, "cancelled")
    gone = set(range(100, 104))
    with Held(srv, model):
        sockets = [_raw_post(srv, body(seed)) for seed in sorted(gone)]
        wait_until(lambda: _depth(srv) == len(gone))
        for sock in sockets:
            sock.close()  # the clients go away while their requests wait for the model
        wait_until(lambda: _dropped(srv, "cancelled") - before == len(gone))
        assert _depth(srv) == 0
    assert _ran(model, gone) == set()
    assert httpx.post(f"{srv.http_url}/predict", json=body(2)).status_code == 200
    text = httpx.get(f"{srv.http_url}/metrics").text
    assert 'nhuman_requests_total{code="499",transport="http"}' in text
    assert 'nhuman_dropped_requests_total{reason="cancelled"}' in text


def test_grpc_calls_and_streams_cancelled_while_queued_never_reach_the_model(held) -> None:
    # This failed about 1 run in 2: the handlers were cancelled, but `deque.remove` compared the
    # queued items by value (dataclass equality down to numpy arrays: a ValueError, taken for
    # "not queued"), so only an item at the head of the queue was ever removed. Fixed in batching.
    srv, model = held
    before = _dropped(srv, "cancelled")
    unary, streamed = {200, 201}, {210, 211, 212}
    with Held(srv, model), grpc.insecure_channel(srv.grpc_target) as channel:
        stub = pb_grpc.PredictorStub(channel)
        calls = [stub.Predict.future(grpc_request(body(seed)), timeout=60) for seed in sorted(unary)]
        ticks = [
            pb.StreamPredictRequest(request_id=str(seed), request=grpc_request(body(seed))) for seed in sorted(streamed)
        ]
        stream = stub.StreamPredict(iter(ticks), timeout=60)  # read ahead: all three wait in the queue
        wait_until(lambda: _depth(srv) == len(unary) + len(streamed))
        for call in calls:
            call.cancel()
        stream.cancel()  # the robot goes away mid-stream
        wait_until(lambda: _dropped(srv, "cancelled") - before == len(unary) + len(streamed))
    assert _ran(model, unary | streamed) == set()
    with grpc.insecure_channel(srv.grpc_target) as channel:
        assert pb_grpc.PredictorStub(channel).Predict(grpc_request(body(3)), timeout=30).seed == 3


def test_a_grpc_deadline_that_expires_in_the_queue_never_runs_the_model(held) -> None:
    srv, model = held
    before = _dropped(srv, "deadline") + _dropped(srv, "cancelled")
    with Held(srv, model), grpc.insecure_channel(srv.grpc_target) as channel:
        with pytest.raises(grpc.RpcError) as err:
            pb_grpc.PredictorStub(channel).Predict(grpc_request(body(300)), timeout=0.5)
        assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        # The server's own timer (the call's time remaining) or the call's cancellation drops it.
        wait_until(lambda: _dropped(srv, "deadline") + _dropped(srv, "cancelled") - before == 1)
    assert _ran(model, {300}) == set()


def test_a_deadline_already_past_is_refused_before_the_queue(held) -> None:
    srv, model = held
    query = to_query(orjson.dumps(body(301)))
    with pytest.raises(DeadlineExceeded, match="before the request was queued"):
        srv.call(srv.predictor.predict(query, timeout=1.0, received=time.monotonic() - 2.0))
    with pytest.raises(DeadlineExceeded, match="no answer within"), Held(srv, model):
        srv.call(srv.predictor.predict(query, timeout=0.2))  # expires while queued
    assert _ran(model, {301}) == set()


def test_the_http_request_timeout_answers_504_and_drops_the_queued_request(artifact: Path) -> None:
    model = InstrumentedModel()
    # Warm: a first TorchScript run can take 1 s. One call at a time: the held one queues the next.
    s = settings(artifact, request_timeout_s=1.0, warmup=True, model_concurrency=1)
    with running_server(s, Predictor(s, loader=model.load)) as srv:
        model.gate.clear()
        results: queue.Queue = queue.Queue()
        first = threading.Thread(
            target=lambda: results.put(httpx.post(f"{srv.http_url}/predict", json=body(1), timeout=30))
        )
        first.start()
        wait_until(model.waiting.is_set)
        late = httpx.post(f"{srv.http_url}/predict", json=body(400), timeout=30)
        assert late.status_code == 504 and late.json()["code"] == "deadline_exceeded"
        assert _dropped(srv, "deadline") == 1
        model.gate.set()
        first.join(30)
        assert results.get(timeout=1).status_code == 504  # timed out too, but inside the model: not dropped
        wait_until(lambda: _ran(model, {1}) == {1})  # the model call finishes after its caller gave up
        assert _ran(model, {400}) == set()
        assert httpx.post(f"{srv.http_url}/predict", json=body(2), timeout=30).status_code == 200


def test_a_failing_model_call_fails_only_its_batch_and_the_next_batch_succeeds(
    held, caplog: pytest.LogCaptureFixture
) -> None:
    srv, model = held
    caplog.set_level(logging.ERROR, logger="service")
    message = "model call failed: RuntimeError: injected fault: the model call raised"
    http_results: dict[int, httpx.Response] = {}
    with httpx.Client(base_url=srv.http_url, timeout=60) as client, grpc.insecure_channel(srv.grpc_target) as channel:
        stub = pb_grpc.PredictorStub(channel)

        def post(payload: dict) -> threading.Thread:
            seed = payload["seed"]
            t = threading.Thread(target=lambda: http_results.update({seed: client.post("/predict", json=payload)}))
            t.start()
            return t

        with Held(srv, model) as h:
            # One batch (same horizon and output): the poisoned request, another HTTP one, a gRPC
            # call and a gRPC stream's tick. A different horizon waits for a batch of its own.
            threads = [post(body(POISON)), post(body(501))]
            wait_until(lambda: _depth(srv) == 2)
            unary = stub.Predict.future(grpc_request(body(502)), timeout=60)
            ticks: queue.Queue = queue.Queue()
            stream = stub.StreamPredict(iter(ticks.get, None), timeout=60)
            ticks.put(pb.StreamPredictRequest(request_id="tick-1", request=grpc_request(body(503))))
            wait_until(lambda: _depth(srv) == 4)
            threads.append(post(scene_body(agents=3, plans=2, horizon=6, num_samples=5, seed=504)))
            wait_until(lambda: _depth(srv) == 5)
        for t in threads:
            t.join(60)
        assert h.results.get(timeout=5).status_code == 200  # the batch before
        for seed in (POISON, 501):
            r = http_results[seed]
            assert r.status_code == 500, r.text
            assert r.json() == {
                "code": "model_failure",
                "message": message,
                "status": "INTERNAL",
                "kind": "model_failure",
                "field": None,
                "reason": message,
            }
        with pytest.raises(grpc.RpcError) as err:
            unary.result(timeout=60)
        assert err.value.code() == grpc.StatusCode.INTERNAL and err.value.details() == message
        reply = next(stream)
        assert reply.request_id == "tick-1" and reply.error.code == "INTERNAL" and reply.error.message == message
        assert (reply.error.status, reply.error.kind, reply.error.reason) == (pb.INTERNAL, "model_failure", message)
        ticks.put(pb.StreamPredictRequest(request_id="tick-2", request=grpc_request(body(505))))
        assert next(stream).prediction.seed == 505  # the stream goes on
        ticks.put(None)
        assert http_results[504].status_code == 200  # the batch after
        again = client.post("/predict", json=body(506))  # the same connection, still open
        assert again.status_code == 200 and again.json()["seed"] == 506
    assert sorted(next(c for c in model.seeds if POISON in c)) == [501, 502, 503, POISON]
    failures = [r for r in caplog.records if "model call of 4 request(s) failed" in r.getMessage()]
    assert len(failures) == 1 and failures[0].exc_info is not None
    assert "injected fault" in caplog.text and "Traceback" in caplog.text
