"""Closed-loop load over HTTP and gRPC streams with every answer checked.

Shared by the smoke test (``tests/test_service_load.py``) and ``benchmarks/load_bench.py``.
Each of N clients holds an HTTP connection (`clients.AsyncClient`, no retries) and one
gRPC ``StreamPredict`` stream (`clients.AsyncGrpcClient.stream`) and alternates between
them, one request at a time (closed loop), over a fixed set of scenes with fixed seeds.
Every answer is one of:

- ``ok``: right agents and plans in order, right shapes, finite numbers, and equal to the
  reference answer of that scene (taken once, unloaded, before the run; float32 values,
  within 1e-4 m: batched and unbatched model calls may differ in the last bit);
- ``overloaded``: the deliberate refusal past capacity (HTTP 503 ``overloaded``, gRPC
  ``RESOURCE_EXHAUSTED`` on the stream); the client waits ``backoff_s`` and goes on;
- ``mismatch``: a well-formed answer (agents, plans, shapes, finite numbers, seed and
  edges right) whose samples or latents differ from the reference: the same request and
  seed gave another answer under load (with a bfloat16 decoder, batch company moves a
  sample by millimetres);
- ``error``: anything else (a malformed or wrong answer, another status, a broken stream
  or connection), kept with its description.
"""

from __future__ import annotations

import asyncio
import time
from collections import Counter
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field

import numpy as np

from clients import AsyncClient, AsyncGrpcClient, Prediction, Snapshot
from clients.errors import NhumanError
from clients.retry import NO_RETRY
from service.testing import scene_body

TOLERANCE_M = 1e-4
OUTCOMES = ("ok", "overloaded", "mismatch", "error")


def load_scenes() -> list[Snapshot]:
    """The scenes of the mix, each with a fixed seed: the standard scene (10 people + robot, one
    plan, 20 samples, horizon 12), a small one, one with three plans, one unconditioned, one
    most-likely."""
    bodies = [
        scene_body(agents=10, plans=1, horizon=12, num_samples=20, seed=11, rng_seed=0),
        scene_body(agents=2, plans=1, horizon=12, num_samples=20, seed=12, rng_seed=1),
        scene_body(agents=4, plans=3, horizon=8, num_samples=10, seed=13, rng_seed=2),
        scene_body(agents=6, plans=0, horizon=12, num_samples=20, seed=14, rng_seed=3, history=5),
        scene_body(agents=8, plans=2, horizon=12, num_samples=1, seed=15, rng_seed=4, output="most_likely"),
    ]
    return [Snapshot.from_json(b) for b in bodies]


def check(prediction: Prediction, reference: Prediction) -> str | None:
    """None if ``prediction`` is the reference answer; otherwise what differs (a description
    starting "values:" when only the numbers differ, see `deviation`)."""
    got = [(p.agent_id, p.plan_index) for p in prediction.predictions]
    want = [(p.agent_id, p.plan_index) for p in reference.predictions]
    if got != want:
        return f"agents/plans {got[:4]}... != {want[:4]}..."
    if prediction.seed != reference.seed:
        return f"seed {prediction.seed} != {reference.seed}"
    if sorted(map(sorted, prediction.edges)) != sorted(map(sorted, reference.edges)):
        return "edges differ"
    for p, r in zip(prediction.predictions, reference.predictions, strict=True):
        if p.samples.shape != r.samples.shape or p.latent.shape != r.latent.shape:
            return f"{p.agent_id}: shape {p.samples.shape} != {r.samples.shape}"
        if not np.isfinite(p.samples).all():
            return f"{p.agent_id}: non-finite samples"
    for p, r in zip(prediction.predictions, reference.predictions, strict=True):
        if not np.array_equal(p.latent, r.latent):
            return f"values: {p.agent_id}/{p.plan_index}: latent differs"
        if deviation(p.samples, r.samples) > TOLERANCE_M:
            return f"values: {p.agent_id}/{p.plan_index}: samples differ by {deviation(p.samples, r.samples):.3g} m"
    return None


def deviation(a: np.ndarray, b: np.ndarray) -> float:
    """Largest difference in metres between two sample arrays, as float32 (the wire's type)."""
    return float(np.abs(a.astype(np.float32) - b.astype(np.float32)).max(initial=0.0))


async def references(http_url: str, grpc_target: str, scenes: list[Snapshot]) -> list[Prediction]:
    """One unloaded answer per scene over HTTP; unary gRPC must give the same (or this raises)."""
    async with AsyncClient(http_url, retry=NO_RETRY, timeout=60) as client:
        refs = [await client.predict(s) for s in scenes]
    async with AsyncGrpcClient(grpc_target, retry=NO_RETRY, timeout=60) as client:
        for n, (scene, ref) in enumerate(zip(scenes, refs, strict=True)):
            problem = check(await client.predict(scene), ref)
            if problem is not None:
                raise AssertionError(f"scene {n}: gRPC and HTTP answers differ unloaded: {problem}")
    return refs


@dataclass
class LoadResult:
    clients: int
    requests: int = 0  # answered, whatever the outcome
    outcomes: Counter = field(default_factory=Counter)
    by_transport: Counter = field(default_factory=Counter)  # (transport, outcome) -> n
    latencies_ms: dict[str, list[float]] = field(default_factory=lambda: {"http": [], "grpc": []})
    errors: list[str] = field(default_factory=list)
    mismatch_examples: list[str] = field(default_factory=list)
    max_mismatch_m: float = 0.0
    elapsed_s: float = 0.0

    def record(self, transport: str, outcome: str, latency_s: float, error: str | None = None) -> None:
        self.requests += 1
        self.outcomes[outcome] += 1
        self.by_transport[transport, outcome] += 1
        if outcome == "ok":
            self.latencies_ms[transport].append(latency_s * 1000.0)
        kept = self.mismatch_examples if outcome == "mismatch" else self.errors
        if error is not None and len(kept) < 50:
            kept.append(f"{transport}: {error}")

    def summary(self) -> dict:
        ok = [v for values in self.latencies_ms.values() for v in values]

        def pct(values: list[float], q: float) -> float | None:
            return float(np.percentile(values, q)) if values else None

        return {
            "clients": self.clients,
            "requests": self.requests,
            "ok": self.outcomes["ok"],
            "overloaded": self.outcomes["overloaded"],
            "mismatches": self.outcomes["mismatch"],
            "max_mismatch_m": self.max_mismatch_m,
            "errors": self.outcomes["error"],
            "http": {o: self.by_transport["http", o] for o in OUTCOMES},
            "grpc": {o: self.by_transport["grpc", o] for o in OUTCOMES},
            "p50_ms": pct(ok, 50),
            "p99_ms": pct(ok, 99),
            "http_p50_ms": pct(self.latencies_ms["http"], 50),
            "grpc_p50_ms": pct(self.latencies_ms["grpc"], 50),
            "ok_per_s": self.outcomes["ok"] / self.elapsed_s if self.elapsed_s else 0.0,
            "elapsed_s": self.elapsed_s,
            "first_errors": self.errors[:10],
            "first_mismatches": self.mismatch_examples[:3],
        }


def _overloaded(error: Exception) -> bool:
    if not isinstance(error, NhumanError):
        return False
    return (error.status == 503 and error.code == "overloaded") or (
        error.status == "RESOURCE_EXHAUSTED" and "overloaded" in error.message
    )


class _Stream:
    """One client's StreamPredict call: send a snapshot, await its reply (reopened if it breaks)."""

    def __init__(self, client: AsyncGrpcClient) -> None:
        self.client = client
        self.queue: asyncio.Queue[tuple[str, Snapshot] | None] = asyncio.Queue()
        self.replies: AsyncIterator | None = None

    async def _messages(self) -> AsyncIterator[tuple[str, Snapshot]]:
        while (item := await self.queue.get()) is not None:
            yield item

    async def ask(self, request_id: str, snapshot: Snapshot):
        if self.replies is None:
            self.replies = self.client.stream(self._messages())
        await self.queue.put((request_id, snapshot))
        try:
            return await self.replies.__anext__()
        except BaseException:
            await self.reset()
            raise

    async def reset(self) -> None:
        if self.replies is not None:
            await self.queue.put(None)
            await self.replies.aclose()
        self.queue = asyncio.Queue()
        self.replies = None

    async def close(self) -> None:
        if self.replies is not None:
            await self.queue.put(None)
            async for _ in self.replies:  # the stream ends once its messages do
                pass
            self.replies = None


async def run_load(
    http_url: str,
    grpc_target: str,
    *,
    clients: int,
    requests: int,
    scenes: list[Snapshot],
    refs: list[Prediction],
    max_seconds: float | None = None,
    backoff_s: float = 0.01,
    progress: Callable[[int], None] | None = None,
) -> LoadResult:
    """``requests`` answers (or ``max_seconds``) from ``clients`` closed-loop clients, all checked."""
    result = LoadResult(clients)
    issued = 0
    started = time.perf_counter()
    deadline = None if max_seconds is None else started + max_seconds

    async def one(i: int, http: AsyncClient, stream: _Stream) -> None:
        nonlocal issued
        k = 0
        while issued < requests and (deadline is None or time.perf_counter() < deadline):
            issued += 1
            n = (i * 7 + k) % len(scenes)
            transport = "http" if (i + k) % 2 == 0 else "grpc"
            k += 1
            t = time.perf_counter()
            outcome, error = "ok", None
            try:
                if transport == "http":
                    prediction = await http.predict(scenes[n])
                else:
                    reply = await stream.ask(f"c{i}-{k}", scenes[n])
                    if reply.request_id != f"c{i}-{k}":
                        raise AssertionError(f"reply for {reply.request_id!r} to request c{i}-{k}")
                    prediction = reply.result()
                error = check(prediction, refs[n])
                outcome = "ok" if error is None else "mismatch" if error.startswith("values:") else "error"
                if outcome == "mismatch":
                    worst = max(
                        deviation(p.samples, r.samples) for p, r in zip(prediction.predictions, refs[n].predictions)
                    )
                    result.max_mismatch_m = max(result.max_mismatch_m, worst)
            except Exception as exc:
                outcome = "overloaded" if _overloaded(exc) else "error"
                error = None if outcome == "overloaded" else f"{type(exc).__name__}: {exc}"
            result.record(transport, outcome, time.perf_counter() - t, error)
            if progress is not None:
                progress(result.requests)
            if outcome == "overloaded":
                await asyncio.sleep(backoff_s)

    async with AsyncGrpcClient(grpc_target, retry=NO_RETRY, timeout=60) as grpc_client:
        https = [AsyncClient(http_url, retry=NO_RETRY, timeout=60) for _ in range(clients)]
        streams = [_Stream(grpc_client) for _ in range(clients)]
        try:
            await asyncio.gather(*(one(i, https[i], streams[i]) for i in range(clients)))
            result.elapsed_s = time.perf_counter() - started
            for stream in streams:
                await stream.close()
        finally:
            for http in https:
                await http.aclose()
    return result
