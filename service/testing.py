"""Run a real `Server` in a background thread (tests, benchmarks, tools).

    with running_server(Settings(host="127.0.0.1", http_port=0, grpc_port=0, model=path)) as srv:
        httpx.post(f"{srv.http_url}/predict", ...)

The server gets its own event loop in its own thread, so the caller can use blocking
clients. Leaving the block shuts it down gracefully (as SIGTERM does).

``python -m service.testing serve --set model_concurrency=1 [nhuman serve flags]`` is
``nhuman serve`` with internal constants changed, for the benchmarks' A/B comparisons.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable, Coroutine, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from service.predictor import Predictor
from service.server import Server
from service.settings import Settings
from service.sockets import address

T = TypeVar("T")


class RunningServer:
    def __init__(self, server: Server, loop: asyncio.AbstractEventLoop) -> None:
        self.server = server
        self.loop = loop

    @property
    def predictor(self) -> Predictor:
        return self.server.predictor

    @property
    def http_url(self) -> str:
        scheme = "https" if self.server.settings.tls_cert_file is not None else "http"
        return f"{scheme}://{address(self.server.settings.host, self.server.http_port)}"

    @property
    def grpc_target(self) -> str:
        return address(self.server.settings.host, self.server.grpc_port)

    def call(self, coroutine: Coroutine[Any, Any, T], timeout: float | None = 60.0) -> T:
        """Run ``coroutine`` on the server's loop and return its result."""
        return asyncio.run_coroutine_threadsafe(coroutine, self.loop).result(timeout)

    def wait_ready(self, timeout: float = 60.0) -> bool:
        return self.call(self.predictor.wait_loaded(timeout), timeout + 5)

    def shutdown(self, timeout: float = 60.0) -> None:
        self.call(self.server.shutdown(), timeout)


@contextmanager
def running_server(
    settings: Settings,
    predictor: Predictor | None = None,
    *,
    wait_ready: bool = True,
    make_predictor: Callable[[Settings], Predictor] | None = None,
) -> Iterator[RunningServer]:
    """A started server on its own thread; shut down (gracefully) on exit."""
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, name="nhuman-test-server", daemon=True)
    thread.start()
    if predictor is None and make_predictor is not None:
        predictor = make_predictor(settings)

    async def start() -> Server:
        server = Server(settings, predictor)
        await server.start()
        return server

    try:
        server = asyncio.run_coroutine_threadsafe(start(), loop).result(60)
        running = RunningServer(server, loop)
        if wait_ready:
            running.wait_ready()
        try:
            yield running
        finally:
            running.shutdown()
    finally:
        loop.call_soon_threadsafe(loop.stop)
        thread.join(10)
        loop.close()


# Fault injection: a wrapper around a loaded model -------------------------------------


class InstrumentedModel:
    """A loaded model (``model.export.load``) wrapped for tests: it records every call, can hold
    calls at a gate and can fail chosen calls. Pass it through the predictor's ``loader`` seam:

        model = InstrumentedModel()
        Predictor(settings, loader=model.load)

    ``seeds`` lists the seeds of the requests of each call, so a test tells which requests
    reached the model. ``fail(requests)`` returns an exception to raise for that call, or None.
    """

    def __init__(self, fail: Callable[[Sequence[Any]], BaseException | None] | None = None) -> None:
        self.fail = fail
        self.gate = threading.Event()  # cleared: calls wait here (up to 30 s) before running
        self.gate.set()
        self.waiting = threading.Event()  # set while a call waits at the closed gate
        self.seeds: list[list[int]] = []
        self._lock = threading.Lock()
        self._model: Any = None

    def load(self, path: Path) -> InstrumentedModel:
        from model.export import load

        self._model = load(path)
        return self

    def __getattr__(self, name: str) -> Any:  # config, metadata, ...: the wrapped model's
        if name.startswith("_") or self._model is None:
            raise AttributeError(name)
        return getattr(self._model, name)

    @property
    def requests_run(self) -> int:
        """Requests that went through the model (or failed in it), all calls together."""
        with self._lock:
            return sum(len(call) for call in self.seeds)

    def predict(self, requests: Sequence[Any], **options: Any) -> Any:
        if not self.gate.is_set():
            self.waiting.set()
            self.gate.wait(30)
            self.waiting.clear()
        with self._lock:
            self.seeds.append([int(r.seed) for r in requests])
        error = self.fail(requests) if self.fail is not None else None
        if error is not None:
            raise error
        return self._model.predict(requests, **options)


def wait_until(condition: Callable[[], bool], timeout: float = 20.0, interval: float = 0.005) -> None:
    """Poll ``condition`` until true; AssertionError after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"condition not met within {timeout} s")
        time.sleep(interval)


# Scenes and artifacts for tests and benchmarks ----------------------------------------


def export_test_model(path: str | Path, *, seed: int = 0, frame: str = "world") -> Path:
    """A small artifact with random weights (wire tests need no trained model)."""
    import torch

    from model.config import ModelConfig
    from model.export import export
    from model.network import NHumanModel

    torch.manual_seed(seed)
    export(NHumanModel(ModelConfig(frame=frame)), path, name="test", version="0")
    return Path(path)


def make_test_certificate(folder: str | Path, *, days: int = 1) -> tuple[Path, Path]:
    """A self-signed certificate for 127.0.0.1 and localhost and its key, made now (needs the
    ``cryptography`` dev dependency): ``(cert.pem, key.pem)``; the certificate is its own CA."""
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    folder = Path(folder)
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "nhuman test")])
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(
            x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False,
        )
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    cert_path, key_path = folder / "cert.pem", folder / "key.pem"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    return cert_path, key_path


def scene_body(
    *,
    agents: int = 10,
    plans: int = 1,
    horizon: int = 12,
    num_samples: int = 20,
    history: int = 8,
    seed: int | None = 7,
    output: str = "samples",
    rng_seed: int = 0,
) -> dict[str, Any]:
    """A JSON ``/predict`` body: ``agents`` walking people near a robot with ``plans`` plans.

    ``agents=10, plans=1`` is the standard benchmark scene (10 people + the robot).
    """
    import numpy as np

    rng = np.random.default_rng(rng_seed)
    people = []
    for i in range(agents):
        start = rng.uniform(-4.0, 4.0, 2)
        velocity = rng.normal(0.0, 0.6, 2)
        track = start + np.arange(history)[:, None] * 0.4 * velocity
        people.append({"id": f"p{i}", "type": "PEDESTRIAN", "history": track.round(4).tolist()})
    robot_track = np.stack([np.zeros(history), 0.4 * np.arange(history) - 2.0], axis=1)
    people.append({"id": "robot", "type": "PEDESTRIAN", "history": robot_track.tolist()})
    present = robot_track[-1]
    candidates = []
    for p in range(plans):
        angle = np.pi / 2 + (p - (plans - 1) / 2) * 0.3
        step = 0.4 * np.array([np.cos(angle), np.sin(angle)])
        candidates.append((present + np.arange(1, horizon + 1)[:, None] * step).round(4).tolist())
    body: dict[str, Any] = {
        "dt": 0.4,
        "agents": people,
        "conditioning": {"agent_id": "robot", "plans": candidates} if plans else None,
        "horizon": horizon,
        "num_samples": num_samples,
        "output": output,
    }
    if seed is not None:
        body["seed"] = seed
    if not plans:
        del body["conditioning"]
    return body


def grpc_request(body: dict[str, Any]) -> Any:
    """The gRPC ``PredictRequest`` of a JSON ``/predict`` body (same fields, same meaning)."""
    from service.gen.nhuman.v1 import predictor_pb2 as pb

    def points(values: list) -> list:
        return [pb.Point(x=x, y=y) for x, y in values]

    request = pb.PredictRequest(
        agents=[pb.Agent(id=a["id"], type=a["type"], history=points(a["history"])) for a in body.get("agents", [])]
    )
    for name in ("dt", "horizon", "num_samples", "seed", "deadline_ms"):
        if body.get(name) is not None:
            setattr(request, name, body[name])
    if body.get("output") is not None:
        request.output = {"samples": pb.OUTPUT_SAMPLES, "most_likely": pb.OUTPUT_MOST_LIKELY}[body["output"]]
    cond = body.get("conditioning")
    if cond is not None:
        request.conditioning.agent_id = cond["agent_id"]
        for plan in cond["plans"]:
            request.conditioning.plans.add(points=points(plan))
    return request


def main(argv: Sequence[str] | None = None) -> None:
    import json
    import sys

    from service.cli import run, settings_from_args

    argv = list(sys.argv[1:] if argv is None else argv)
    internal: dict[str, Any] = {}
    while "--set" in argv:
        i = argv.index("--set")
        name, _, value = argv[i + 1].partition("=")
        try:
            internal[name] = json.loads(value)
        except json.JSONDecodeError:
            internal[name] = value
        del argv[i : i + 2]
    run(settings_from_args(argv, **internal))


if __name__ == "__main__":
    main()
