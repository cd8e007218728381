"""Settings, readiness, failed loads, and SIGTERM with requests in flight (a real `nhuman serve`)."""

from __future__ import annotations

import itertools
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from model.export import load
from service.cli import settings_from_args
from service.gen.nhuman.v1 import predictor_pb2 as pb
from service.gen.nhuman.v1 import predictor_pb2_grpc as pb_grpc
from service.predictor import Predictor
from service.settings import Settings, default_model_path
from service.testing import grpc_request, running_server, scene_body, wait_until

ROOT = Path(__file__).resolve().parent.parent


def test_settings_default_to_the_shipped_model_and_standard_ports(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(os.environ):
        if name.startswith("NHUMAN_"):
            monkeypatch.delenv(name)
    s = Settings()
    assert (s.http_port, s.grpc_port) == (8000, 50051)
    assert s.model == default_model_path() and s.model.parts[-3:] == ("model", "artifacts", "pedestrians.pt")


def test_settings_read_the_environment_and_flags_win(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NHUMAN_HTTP_PORT", "9001")
    monkeypatch.setenv("NHUMAN_GRPC_PORT", "9002")
    monkeypatch.setenv("NHUMAN_MODEL", "/tmp/a.pt")
    monkeypatch.setenv("NHUMAN_MAX_SAMPLES", "50")
    s = settings_from_args(["serve"])
    assert (s.http_port, s.grpc_port, str(s.model), s.max_samples) == (9001, 9002, "/tmp/a.pt", 50)
    assert s.default_samples == 20
    monkeypatch.setenv("NHUMAN_MAX_SAMPLES", "5")  # below the 20 a request without num_samples gets
    assert settings_from_args(["serve"]).default_samples == 5
    monkeypatch.setenv("NHUMAN_MAX_SAMPLES", "5.0")  # as the field itself reads it
    assert settings_from_args(["serve"]).default_samples == 5
    s = settings_from_args(["serve", "--http-port", "1", "--grpc-port", "2", "--model", "/tmp/b.pt"])
    assert (s.http_port, s.grpc_port, str(s.model)) == (1, 2, "/tmp/b.pt")


def test_bad_settings_stop_the_cli_with_a_message(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NHUMAN_QUEUE_MAX", "0")
    with pytest.raises(SystemExit, match="queue_max"):
        settings_from_args(["serve"])


def _health(target: str) -> int:
    with grpc.insecure_channel(target) as channel:
        return health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=5).status


def test_ready_only_after_the_model_is_loaded(artifact: Path) -> None:
    gate = threading.Event()

    def slow_loader(path: Path):
        assert gate.wait(30)
        return load(path)

    s = Settings(host="127.0.0.1", http_port=0, grpc_port=0, model=artifact, warmup=False)
    with running_server(s, Predictor(s, loader=slow_loader), wait_ready=False) as srv:
        try:
            assert httpx.get(f"{srv.http_url}/healthz").status_code == 200
            r = httpx.get(f"{srv.http_url}/readyz")
            assert r.status_code == 503 and r.json()["status"] == "loading"
            early = httpx.post(f"{srv.http_url}/predict", json=scene_body(agents=2))
            assert early.status_code == 503 and early.json()["code"] == "not_ready"
            assert httpx.get(f"{srv.http_url}/model").status_code == 503
            assert _health(srv.grpc_target) == health_pb2.HealthCheckResponse.NOT_SERVING
        finally:
            gate.set()
        assert srv.wait_ready()
        assert httpx.get(f"{srv.http_url}/readyz").json() == {"status": "ready"}
        assert httpx.post(f"{srv.http_url}/predict", json=scene_body(agents=2)).status_code == 200
        for _ in range(100):  # health follows readiness
            if _health(srv.grpc_target) == health_pb2.HealthCheckResponse.SERVING:
                break
            time.sleep(0.02)
        assert _health(srv.grpc_target) == health_pb2.HealthCheckResponse.SERVING


def test_a_missing_model_file_is_never_ready_and_says_why(tmp_path: Path) -> None:
    missing = tmp_path / "nope.pt"
    s = Settings(host="127.0.0.1", http_port=0, grpc_port=0, model=missing)
    with running_server(s) as srv:
        r = httpx.get(f"{srv.http_url}/readyz")
        assert r.status_code == 503 and r.json()["status"] == "failed"
        assert "does not exist" in r.json()["message"] and "nope.pt" in r.json()["message"]
        p = httpx.post(f"{srv.http_url}/predict", json=scene_body(agents=2))
        assert p.status_code == 503 and "failed to load" in p.json()["message"]
        with grpc.insecure_channel(srv.grpc_target) as channel, pytest.raises(grpc.RpcError) as err:
            pb_grpc.PredictorStub(channel).Predict(grpc_request(scene_body(agents=2)), timeout=5)
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE


def test_a_corrupt_model_file_is_never_ready(tmp_path: Path) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torchscript archive")
    s = Settings(host="127.0.0.1", http_port=0, grpc_port=0, model=bad)
    with running_server(s) as srv:
        r = httpx.get(f"{srv.http_url}/readyz")
        assert r.status_code == 503 and "not a TorchScript archive" in r.json()["message"]


NO_WARMUP = ("--set", "warmup=false")  # `nhuman serve` with that internal constant changed
_LISTENING = re.compile(r"serving HTTP on http://127\.0\.0\.1:(\d+) and gRPC on 127\.0\.0\.1:(\d+)")


def test_sigterm_finishes_requests_in_flight_refuses_new_ones_and_exits_0(artifact: Path) -> None:
    # One process here (its five requests in one predictor); the 16-client test below runs the workers.
    env = {**os.environ, "NHUMAN_HOST": "127.0.0.1", "NHUMAN_SHUTDOWN_GRACE_S": "30", "NHUMAN_WORKERS": "1"}
    cmd = [sys.executable, "-m", "service.testing", "serve", *NO_WARMUP, "--http-port", "0", "--grpc-port", "0"]
    cmd += ["--model", str(artifact)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    try:
        lines: list[str] = []
        while (match := _LISTENING.search("".join(lines))) is None:
            line = proc.stderr.readline()
            assert line, f"server exited: {''.join(lines)}"
            lines.append(line)
        drain = threading.Thread(target=proc.stderr.read, daemon=True)  # keep the pipe drained
        drain.start()
        http = f"http://127.0.0.1:{match.group(1)}"
        grpc_target = f"127.0.0.1:{match.group(2)}"
        for _ in range(300):
            if httpx.get(f"{http}/readyz").status_code == 200:
                break
            time.sleep(0.05)
        # 20,000 rows each (two model calls at once share the cores), so that all five are still in
        # flight when the last arrives (at 10,000 rows the first two could finish first on a fast CPU).
        heavy = scene_body(agents=20, plans=1, num_samples=1000)
        results: list[int] = []

        def send() -> None:
            results.append(httpx.post(f"{http}/predict", json=heavy, timeout=60).status_code)

        threads = [threading.Thread(target=send) for _ in range(4)]
        with grpc.insecure_channel(grpc_target) as channel:
            stub = pb_grpc.PredictorStub(channel)
            ticks: queue.Queue = queue.Queue()
            stream = stub.StreamPredict(iter(ticks.get, None), timeout=60)
            tick = pb.StreamPredictRequest(request_id="t0", request=grpc_request(scene_body(agents=2)))
            ticks.put(tick)
            assert next(stream).request_id == "t0"  # a robot's stream, open across the SIGTERM
            for t in threads:  # only now: t0 must not wait behind them
                t.start()
            in_flight_grpc = stub.Predict.future(grpc_request(heavy), timeout=60)
            for _ in range(200):  # until the server holds the requests
                metrics = httpx.get(f"{http}/metrics").text
                if re.search(r"^nhuman_in_flight 5\.0$", metrics, re.M):
                    break
                time.sleep(0.01)
            else:
                pytest.fail("the five requests never reached the server together")
            proc.send_signal(signal.SIGTERM)
            time.sleep(0.1)
            refused = httpx.post(f"{http}/predict", json=scene_body(agents=2), timeout=10)
            assert refused.status_code == 503 and refused.json()["code"] == "shutting_down"
            assert httpx.get(f"{http}/readyz").status_code == 503
            assert _health(grpc_target) == health_pb2.HealthCheckResponse.NOT_SERVING
            ticks.put(tick)  # the next tick ends the stream: reconnect elsewhere
            with pytest.raises(grpc.RpcError) as ended:
                next(stream)
            assert ended.value.code() == grpc.StatusCode.UNAVAILABLE
            ticks.put(None)
            assert in_flight_grpc.result(timeout=60).seed == 7
        for t in threads:
            t.join(60)
        assert results == [200, 200, 200, 200]
        assert proc.wait(timeout=60) == 0
        drain.join(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()


def test_the_http_app_alone_starts_and_stops_its_predictor(artifact: Path) -> None:
    import asyncio

    import uvicorn

    from service.http_app import create_app

    s = Settings(host="127.0.0.1", http_port=0, grpc_port=0, model=artifact, warmup=False)
    predictor = Predictor(s)
    server = uvicorn.Server(uvicorn.Config(create_app(s, predictor), host="127.0.0.1", port=0, log_level="warning"))
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_until_complete, args=(server.serve(),), daemon=True)
    thread.start()
    try:
        for _ in range(500):
            if server.started:
                break
            time.sleep(0.01)
        port = server.servers[0].sockets[0].getsockname()[1]
        url = f"http://127.0.0.1:{port}"
        for _ in range(500):
            if httpx.get(f"{url}/readyz").status_code == 200:
                break
            time.sleep(0.02)
        assert httpx.post(f"{url}/predict", json=scene_body(agents=2, num_samples=2)).status_code == 200
    finally:
        server.should_exit = True
        thread.join(30)
        loop.close()
    assert not predictor.started and predictor.state == "draining"


def _serve(artifact: Path, **env: str) -> tuple[subprocess.Popen, str, str, list[str]]:
    """A real ``nhuman serve`` on free ports: (process, HTTP URL, gRPC target, its stderr lines so far
    and to come). `_stop` ends it."""
    environ = {**os.environ, "NHUMAN_HOST": "127.0.0.1", **env}
    cmd = [sys.executable, "-m", "service.testing", "serve", *NO_WARMUP, "--http-port", "0", "--grpc-port", "0"]
    cmd += ["--model", str(artifact)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=environ, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    while (match := _LISTENING.search("".join(lines))) is None:
        line = proc.stderr.readline()
        if not line:
            proc.wait(10)
            pytest.fail(f"server exited: {''.join(lines)}")
        lines.append(line)
    drain = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)  # keep the pipe drained
    drain.start()
    _drains[proc.pid] = drain
    http, target = f"http://127.0.0.1:{match.group(1)}", f"127.0.0.1:{match.group(2)}"
    wait_until(lambda: httpx.get(f"{http}/readyz").status_code == 200, timeout=60, interval=0.05)
    return proc, http, target, lines


_drains: dict[int, threading.Thread] = {}


def _stop(proc: subprocess.Popen) -> None:
    """Kill the server if it still runs; close its stderr once read to the end."""
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    drain = _drains.pop(proc.pid, None)
    if drain is not None:
        drain.join(10)
    proc.stderr.close()


def test_sigterm_under_load_of_16_clients_answers_every_request_or_refuses_it_cleanly(artifact: Path) -> None:
    """8 HTTP clients, 4 gRPC unary callers and 4 gRPC streams send back to back; SIGTERM; each
    gets only correct answers until a clean refusal (503 shutting_down / UNAVAILABLE, or a
    refused connection once the server has exited), never a reset, a 500 or a wrong answer."""
    proc, http, target, stderr = _serve(artifact, NHUMAN_SHUTDOWN_GRACE_S="30", NHUMAN_WORKERS="2")
    done: dict[str, list] = {}  # client -> outcomes: "ok", or the one that ended it
    lock = threading.Lock()

    def record(name: str, outcome: object) -> None:
        with lock:
            done.setdefault(name, []).append(outcome)

    def http_client(n: int) -> None:
        with httpx.Client(base_url=http, timeout=60) as client:
            while True:
                try:
                    r = client.post("/predict", json=scene_body(agents=4, num_samples=20, seed=n))
                except httpx.ConnectError:
                    return record(f"http{n}", "refused")  # the server has exited: no one listens
                except httpx.HTTPError as exc:
                    return record(f"http{n}", f"transport error {type(exc).__name__}: {exc}")
                if r.status_code != 200:
                    return record(f"http{n}", (r.status_code, r.json().get("code")))
                record(f"http{n}", "ok" if r.json()["seed"] == n else f"wrong seed {r.json()['seed']}")

    def unary_client(n: int) -> None:
        with grpc.insecure_channel(target) as channel:
            stub = pb_grpc.PredictorStub(channel)
            while True:
                try:
                    seed = stub.Predict(grpc_request(scene_body(agents=4, num_samples=20, seed=n)), timeout=60).seed
                except grpc.RpcError as exc:
                    return record(f"unary{n}", (exc.code(), exc.details()))
                record(f"unary{n}", "ok" if seed == n else f"wrong seed {seed}")

    def stream_client(n: int) -> None:
        with grpc.insecure_channel(target) as channel:
            ticks: queue.Queue = queue.Queue()
            stream = pb_grpc.PredictorStub(channel).StreamPredict(iter(ticks.get, None), timeout=60)
            try:
                for i in itertools.count():
                    body = scene_body(agents=4, num_samples=20, seed=n)
                    ticks.put(pb.StreamPredictRequest(request_id=f"{n}-{i}", request=grpc_request(body)))
                    reply = next(stream)
                    good = reply.request_id == f"{n}-{i}" and reply.prediction.seed == n
                    record(f"stream{n}", "ok" if good else f"wrong reply {reply}")
            except grpc.RpcError as exc:
                record(f"stream{n}", (exc.code(), exc.details()))
            finally:
                ticks.put(None)

    clients = (
        [threading.Thread(target=http_client, args=(n,)) for n in range(8)]
        + [threading.Thread(target=unary_client, args=(n,)) for n in range(100, 104)]
        + [threading.Thread(target=stream_client, args=(n,)) for n in range(200, 204)]
    )
    try:
        for t in clients:
            t.start()

        def busy() -> bool:
            with lock:
                return len(done) == 16 and all(v.count("ok") >= 3 for v in done.values())

        wait_until(busy, timeout=60)
        in_flight = float(re.search(r"^nhuman_in_flight (\S+)$", httpx.get(f"{http}/metrics").text, re.M).group(1))
        proc.send_signal(signal.SIGTERM)
        for t in clients:
            t.join(60)
        assert not any(t.is_alive() for t in clients)
        assert proc.wait(timeout=60) == 0
    finally:
        _stop(proc)
    for name, outcomes in sorted(done.items()):
        *answers, last = outcomes
        assert set(answers) == {"ok"}, (name, [a for a in answers if a != "ok"])
        if name.startswith("http"):
            assert last in ((503, "shutting_down"), "refused"), (name, last)
        else:
            assert last[0] == grpc.StatusCode.UNAVAILABLE, (name, last)
    assert in_flight >= 1  # there was work in flight to finish
    assert sum(o.count("ok") for o in done.values()) >= 48
    log = "".join(stderr)
    assert "Traceback" not in log and " ERROR " not in log, log[-3000:]
