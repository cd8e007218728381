"""Soak: 100,000 requests mixing HTTP and both stream modes against one server, its RSS sampled.

The server is its own process (``python -m service serve``, the shipped model, float32 by
default so that an answer compares exactly with its reference); the clients are one asyncio
process on the same machine (`clients.AsyncClient`, `clients.AsyncGrpcClient`, no retries).
Each of ``--clients`` clients holds an HTTP connection, an in-order stream and a
newest-first stream, and loops, closed loop, over the five scenes of `tests.load` with fixed
seeds: one HTTP request; one in-order stream message; a burst of three newest-first
messages sent back to back, then their three replies (the older ones of a burst may come
back superseded, naming a later message of the burst). Every answer is compared with its
scene's reference answer (taken unloaded before the run; within 1e-4 m). Outcomes: ok,
superseded, overloaded (the deliberate 503 / RESOURCE_EXHAUSTED), mismatch (a changed
answer) and error (anything else).

The server's RSS is sampled every ``--interval`` seconds. Goal: over the second half of the
run RSS grows by less than 5 MB (the mean of the last tenth of the samples minus that of
the tenth around the midpoint; and a straight line fitted over the second half, times its
length), with 0 errors and 0 changed answers.

    .venv/bin/python benchmarks/soak_bench.py [--requests 100000] [--clients 8] [--model PATH]

Writes soak.md and soak.json in benchmarks/results/<cpu family>/ (``--results DIR``
elsewhere); exits 1 on any error, changed answer or a missed memory goal.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from collections import Counter
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import machine  # noqa: E402  (benchmarks/, the script's folder)
from load_bench import RssSampler, Server  # noqa: E402

from clients import AsyncClient, AsyncGrpcClient, Prediction, Snapshot, StreamReply  # noqa: E402
from clients.errors import NhumanError  # noqa: E402
from clients.retry import NO_RETRY  # noqa: E402
from service.settings import Settings, default_model_path  # noqa: E402
from service.workers import worker_count  # noqa: E402
from tests.load import check, load_scenes, references  # noqa: E402

OUTCOMES = ("ok", "superseded", "overloaded", "mismatch", "error")
BURST = 3  # newest-first messages sent back to back
GOAL_MB = 5.0


class Stream:
    """A StreamPredict call fed from a queue: `send` messages, then `receive` their replies."""

    def __init__(self, client: AsyncGrpcClient, *, newest_first: bool) -> None:
        self.queue: asyncio.Queue[tuple[str, Snapshot] | None] = asyncio.Queue()
        self.replies = client.stream(self._messages(), newest_first=newest_first)

    async def _messages(self) -> AsyncIterator[tuple[str, Snapshot]]:
        while (item := await self.queue.get()) is not None:
            yield item

    def send(self, request_id: str, snapshot: Snapshot) -> None:
        self.queue.put_nowait((request_id, snapshot))

    async def receive(self) -> StreamReply:
        return await self.replies.__anext__()

    async def close(self) -> None:
        await self.queue.put(None)
        async for _ in self.replies:
            pass


class Soak:
    def __init__(self, scenes: list[Snapshot], refs: list[Prediction], total: int) -> None:
        self.scenes, self.refs, self.total = scenes, refs, total
        self.issued = 0
        self.outcomes: Counter = Counter()
        self.by_transport: Counter = Counter()
        self.errors: list[str] = []
        self.elapsed_s = 0.0

    @property
    def done(self) -> int:
        return sum(self.outcomes.values())

    def record(self, transport: str, outcome: str, error: str | None = None) -> None:
        self.outcomes[outcome] += 1
        self.by_transport[transport, outcome] += 1
        if error is not None and len(self.errors) < 50:
            self.errors.append(f"{transport}: {error}")

    def judge(self, transport: str, n: int, prediction: Prediction) -> None:
        problem = check(prediction, self.refs[n])
        outcome = "ok" if problem is None else "mismatch" if problem.startswith("values:") else "error"
        self.record(transport, outcome, problem)

    def failed(self, transport: str, exc: Exception) -> None:
        overloaded = isinstance(exc, NhumanError) and exc.code == "overloaded"
        self.record(transport, "overloaded" if overloaded else "error", None if overloaded else repr(exc))

    def take(self, count: int) -> bool:
        if self.issued + count > self.total:
            return False
        self.issued += count
        return True

    async def client(self, i: int, http: AsyncClient, in_order: Stream, newest: Stream) -> None:
        k = 0
        while True:
            n = (i * 7 + k) % len(self.scenes)
            k += 1
            if not self.take(1):
                return
            try:
                self.judge("http", n, await http.predict(self.scenes[n]))
            except Exception as exc:
                self.failed("http", exc)
            if not self.take(1):
                return
            rid = f"c{i}-{k}"
            in_order.send(rid, self.scenes[n])
            try:
                reply = await in_order.receive()
                if reply.request_id != rid:
                    raise AssertionError(f"in order: reply for {reply.request_id!r} to {rid}")
                self.judge("in_order", n, reply.result())
            except Exception as exc:
                self.failed("in_order", exc)
            if not self.take(BURST):
                return
            burst = [(f"c{i}-{k}-{b}", (n + b) % len(self.scenes)) for b in range(BURST)]
            for rid, m in burst:
                newest.send(rid, self.scenes[m])
            for position, (rid, m) in enumerate(burst):
                try:
                    reply = await newest.receive()
                    if reply.request_id != rid:
                        raise AssertionError(f"newest first: reply for {reply.request_id!r} to {rid}")
                    if reply.superseded:
                        later = {r for r, _ in burst[position + 1 :]}
                        if reply.error.by_request_id not in later:
                            raise AssertionError(f"{rid} superseded by {reply.error.by_request_id}, not a later one")
                        self.record("newest_first", "superseded")
                    else:
                        self.judge("newest_first", m, reply.result())
                except Exception as exc:
                    self.failed("newest_first", exc)


class SoakSampler(RssSampler):
    """The server's RSS against time, with the soak's requests done so far."""

    def __init__(self, server: Server, soak: Soak, interval: float) -> None:
        super().__init__(server, interval, count=lambda: soak.done)

    def summary(self) -> dict:
        t = np.array([s[0] for s in self.samples])
        rss = np.array([s[2] for s in self.samples])
        n = len(rss)
        tenth = max(1, n // 10)
        middle = rss[max(0, n // 2 - tenth // 2) : n // 2 + (tenth + 1) // 2]
        half = t >= t[-1] / 2
        slope = float(np.polyfit(t[half], rss[half], 1)[0]) if half.sum() >= 3 else float("nan")
        return {
            "samples": n,
            "seconds": float(t[-1]),
            "start_mb": float(rss[0]),
            "midpoint_mean_mb": float(middle.mean()),
            "last_tenth_mean_mb": float(rss[-tenth:].mean()),
            "second_half_growth_mb": float(rss[-tenth:].mean() - middle.mean()),
            "second_half_fit_growth_mb": slope * float(t[-1] - t[half][0]),
            "max_mb": float(rss.max()),
            "peak_vmhwm_mb": self.server.rss_mb("VmHWM"),
        }


async def soak(server: Server, args: argparse.Namespace, sampler_box: list) -> Soak:
    scenes = load_scenes()
    refs = await references(server.http, server.grpc, scenes)
    state = Soak(scenes, refs, args.requests)
    async with AsyncGrpcClient(server.grpc, retry=NO_RETRY, timeout=60) as grpc_client:
        https = [AsyncClient(server.http, retry=NO_RETRY, timeout=60) for _ in range(args.clients)]
        in_order = [Stream(grpc_client, newest_first=False) for _ in range(args.clients)]
        newest = [Stream(grpc_client, newest_first=True) for _ in range(args.clients)]
        sampler = SoakSampler(server, state, args.interval)
        sampler_box.append(sampler)
        started = time.monotonic()
        try:
            with sampler:

                async def progress() -> None:
                    while state.done < state.total:
                        await asyncio.sleep(10)
                        rss = sampler.samples[-1][2] if sampler.samples else float("nan")
                        took = time.monotonic() - started
                        print(f"  {state.done} requests, {took:.0f} s, RSS {rss:.1f} MB", flush=True)

                ticker = asyncio.ensure_future(progress())
                await asyncio.gather(*(state.client(i, https[i], in_order[i], newest[i]) for i in range(args.clients)))
                ticker.cancel()
            for stream in in_order + newest:
                await stream.close()
        finally:
            for http in https:
                await http.aclose()
        state.elapsed_s = time.monotonic() - started
    return state


def markdown(summary: dict, info: dict, args: argparse.Namespace) -> str:
    m, o = summary["memory"], summary["outcomes"]
    rows = ["| transport | " + " | ".join(OUTCOMES) + " |", "|---|" + "---|" * len(OUTCOMES)]
    for transport, counts in summary["by_transport"].items():
        rows.append(f"| {transport} | " + " | ".join(str(counts.get(k, 0)) for k in OUTCOMES) + " |")
    return "\n".join(
        [
            "# Soak: HTTP and both stream modes",
            "",
            f"`python benchmarks/soak_bench.py --requests {args.requests} --clients {args.clients}` on "
            f"{machine.line(info)}; model `{Path(args.model).name}`, precision {args.precision}. "
            f"{summary['requests']} requests in {summary['elapsed_s']:.0f} s ({summary['per_s']:.0f}/s): each "
            f"client an HTTP request, an in-order stream message and a burst of {BURST} newest-first messages "
            "in turn, closed loop, every answer compared with its scene's reference.",
            "",
            *rows,
            "",
            f"Server RSS, summed over its processes (`nhuman serve` with its defaults: {summary['workers']} "
            f"workers and their supervisor): {m['start_mb']:.1f} MB once the references were taken, "
            f"{m['midpoint_mean_mb']:.1f} MB at the midpoint, {m['last_tenth_mean_mb']:.1f} MB over the last "
            f"tenth ({m['samples']} samples, every {args.interval:g} s); peak {m['peak_vmhwm_mb']:.1f} MB.",
            "",
            f"- Growth over the second half: {m['second_half_growth_mb']:+.2f} MB (means), "
            f"{m['second_half_fit_growth_mb']:+.2f} MB (fitted line); goal < {GOAL_MB:g} MB: "
            f"{'met' if summary['memory_goal_met'] else 'NOT met'}.",
            f"- Errors: {o.get('error', 0)}; changed answers: {o.get('mismatch', 0)}; superseded: "
            f"{o.get('superseded', 0)}; overloaded: {o.get('overloaded', 0)}.",
            "",
        ]
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--requests", type=int, default=100_000)
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--interval", type=float, default=1.0, help="seconds between two RSS samples")
    parser.add_argument("--precision", default="float32", choices=("auto", "float32", "bfloat16"))
    parser.add_argument("--model", type=Path, default=default_model_path())
    parser.add_argument("--results", type=Path, default=None, help="folder of soak.md and soak.json")
    args = parser.parse_args()
    info = machine.describe()
    server = Server(args.model, {"NHUMAN_PRECISION": args.precision})
    box: list[SoakSampler] = []
    try:
        state = asyncio.run(soak(server, args, box))
        memory = box[0].summary()  # VmHWM: while the server still runs
    finally:
        server.stop()
    growth = max(memory["second_half_growth_mb"], memory["second_half_fit_growth_mb"])
    summary = {
        "machine": info,
        "requests": state.done,
        "elapsed_s": state.elapsed_s,
        "per_s": state.done / state.elapsed_s,
        "outcomes": dict(state.outcomes),
        "by_transport": {
            t: {o: state.by_transport[t, o] for o in OUTCOMES} for t in ("http", "in_order", "newest_first")
        },
        "memory": memory,
        "memory_goal_met": growth < GOAL_MB,
        "workers": worker_count(Settings()),
        "first_errors": state.errors[:10],
        "rss_samples": box[0].samples,
    }
    results = args.results or machine.results_dir()
    results.mkdir(parents=True, exist_ok=True)
    (results / "soak.json").write_text(json.dumps(summary, indent=2) + "\n")
    (results / "soak.md").write_text(markdown(summary, info, args))
    print(markdown(summary, info, args))
    for line in state.errors[:10]:
        print(f"  {line}")
    bad = state.outcomes["error"] + state.outcomes["mismatch"]
    sys.exit(1 if bad or not summary["memory_goal_met"] else 0)


if __name__ == "__main__":
    main()
