"""One gRPC stream under a perception loop: newest first against in order, overloaded and paced.

The server is its own process (``python -m service serve``, the shipped model, on
127.0.0.1); the client is one asyncio process on the same machine speaking the raw
``StreamPredict`` wire (messages built from proto/ alone, no client library), so that its
own cost stays small; on 2 cores it still competes with the server. Every message is the
standard scene (10 people + a robot with one plan, 20 samples, horizon 12). The age of an
answer is the time from the tick that produced its snapshot to the answer's arrival; a
producer that the stream holds back (flow control) still stamps each snapshot with its tick.

1. Unloaded latency: sequential unary ``Predict`` calls, p50.
2. Capacity: one in-order stream kept full (its window of in-flight snapshots), answers a second.
3. Overload: a producer at 2x that capacity for ``--seconds``, newest first (1 and 2 snapshots
   in the model) and in order: answered a second, superseded, p50 / p99 age, and, in order,
   the p50 age of the snapshots sent in each second (the backlog's growth). Then ``--streams``
   newest-first streams (a fleet, one channel each) sharing that rate: their snapshots share
   model calls, as one stream's cannot.
4. Paced loops at 10 Hz and 30 Hz for ``--paced-seconds``, both modes: p50 and p99 age.

    .venv/bin/python benchmarks/stream_bench.py [--seconds 10] [--paced-seconds 10] [--model PATH]

Writes stream.md and stream.json in benchmarks/results/<cpu family>/ (``--results DIR``
elsewhere). Goals: newest first, p50 age <= 2x the unloaded latency and answers at the
capacity; the script prints whether they were met, and exits 1 on any error answer.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import grpc.aio
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import machine  # noqa: E402  (benchmarks/, the script's folder)
from load_bench import Server  # noqa: E402

from service.gen.nhuman.v1 import predictor_pb2 as pb  # noqa: E402
from service.gen.nhuman.v1 import predictor_pb2_grpc as pb_grpc  # noqa: E402
from service.grpc_app import _varint  # noqa: E402
from service.settings import Settings, default_model_path  # noqa: E402
from service.testing import grpc_request, scene_body  # noqa: E402
from service.workers import worker_count  # noqa: E402

STREAM = "/nhuman.v1.Predictor/StreamPredict"


def standard_request(seed: int = 11) -> pb.PredictRequest:
    return grpc_request(scene_body(agents=10, plans=1, horizon=12, num_samples=20, seed=seed, rng_seed=0))


def stream_message(request_id: str, request_field: bytes, options: pb.StreamOptions | None) -> bytes:
    """A ``StreamPredictRequest`` as bytes: its id and options, then the request's field bytes
    (serialized once for the whole run: fields concatenate into one message)."""
    head = pb.StreamPredictRequest(request_id=request_id)
    if options is not None:
        head.options.CopyFrom(options)
    return head.SerializeToString() + request_field


def request_field(request: pb.PredictRequest) -> bytes:
    data = request.SerializeToString()
    key = pb.StreamPredictRequest.DESCRIPTOR.fields_by_name["request"].number << 3 | 2
    return _varint(key) + _varint(len(data)) + data


def options(mode: str, max_in_flight: int | None = None) -> pb.StreamOptions | None:
    if mode == "in order" and max_in_flight is None:
        return None
    out = pb.StreamOptions(mode=pb.STREAM_MODE_NEWEST_FIRST if mode == "newest first" else pb.STREAM_MODE_IN_ORDER)
    if max_in_flight is not None:
        out.max_in_flight = max_in_flight
    return out


def pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


@dataclass
class StreamRun:
    """What came back on one stream: per answered snapshot its send tick and age."""

    label: str
    rate_hz: float | None
    seconds: float
    sent: int = 0
    answered: list[tuple[float, float]] = field(default_factory=list)  # (tick from start s, age s)
    superseded: int = 0
    errors: list[str] = field(default_factory=list)
    missing: int = 0  # sent and never answered (the stream ended first)
    answered_in_window: int = 0  # answers that arrived while the producer ran

    def summary(self) -> dict:
        ages = [age * 1000.0 for _, age in self.answered]
        by_second: dict[int, list[float]] = {}
        for tick, age in self.answered:
            by_second.setdefault(int(tick), []).append(age * 1000.0)
        return {
            "label": self.label,
            "rate_hz": self.rate_hz,
            "seconds": self.seconds,
            "sent": self.sent,
            "answered": len(self.answered),
            "superseded": self.superseded,
            "errors": len(self.errors),
            "missing": self.missing,
            "answered_per_s": self.answered_in_window / self.seconds,
            "age_p50_ms": pct(ages, 50),
            "age_p99_ms": pct(ages, 99),
            "age_p50_ms_by_second_sent": {s: pct(v, 50) for s, v in sorted(by_second.items())},
            "first_errors": self.errors[:5],
        }


async def run_stream(
    channel: grpc.aio.Channel,
    label: str,
    *,
    rate_hz: float | None,
    seconds: float,
    stream_options: pb.StreamOptions | None,
    request: bytes,
    drain_s: float = 30.0,
    max_unanswered: int | None = None,
) -> StreamRun:
    """Send ``rate_hz`` snapshots a second for ``seconds`` (None: as fast as the stream takes
    them, at most ``max_unanswered`` ahead of the replies), then wait up to ``drain_s`` for
    the replies still owed."""
    run = StreamRun(label, rate_hz, seconds)
    ticks: dict[str, float] = {}
    start = time.perf_counter() + 0.05
    stop = start + seconds
    sending = True
    answered = 0
    all_in = asyncio.Event()  # sending is over and every message has its reply
    ahead = asyncio.Semaphore(max_unanswered) if max_unanswered else None

    async def messages():
        nonlocal sending
        n = 0
        while True:
            if ahead is not None:
                await ahead.acquire()
            tick = start + n / rate_hz if rate_hz else max(start, time.perf_counter())
            if tick >= stop:
                break
            if (delay := tick - time.perf_counter()) > 0:
                await asyncio.sleep(delay)
            ticks[str(n)] = tick
            run.sent += 1
            yield stream_message(str(n), request, stream_options)
            n += 1
        sending = False
        if answered == run.sent:
            all_in.set()
        await asyncio.Event().wait()  # the call stays open until it is cancelled

    call = channel.stream_stream(STREAM)(messages(), timeout=seconds + drain_s + 30)

    async def replies() -> None:
        nonlocal answered
        async for data in call:
            now = time.perf_counter()
            reply = pb.StreamPredictResponse.FromString(data)
            tick = ticks[reply.request_id]
            kind = reply.WhichOneof("result")
            if kind == "prediction":
                run.answered.append((tick - start, now - tick))
                if now <= stop:
                    run.answered_in_window += 1
            elif kind == "superseded":
                run.superseded += 1
            else:
                run.errors.append(f"{reply.request_id}: {reply.error.message}")
            answered += 1
            if ahead is not None:
                ahead.release()
            if not sending and answered == run.sent:
                all_in.set()

    reader = asyncio.ensure_future(replies())
    try:
        async with asyncio.timeout(seconds + drain_s):
            await all_in.wait()
    except TimeoutError:
        pass
    finally:
        call.cancel()
        reader.cancel()
        await asyncio.gather(reader, return_exceptions=True)
    run.missing = run.sent - answered
    return run


async def fleet_run(target: str, streams: int, rate_hz: float, seconds: float, request: bytes) -> StreamRun:
    """``streams`` newest-first streams at once, one channel each (robots of a fleet), that
    send ``rate_hz`` between them: one answer set, as if from one stream."""

    async def one() -> StreamRun:
        async with grpc.aio.insecure_channel(target) as channel:
            return await run_stream(
                channel,
                "",
                rate_hz=rate_hz / streams,
                seconds=seconds,
                stream_options=options("newest first"),
                request=request,
                drain_s=max(30.0, 3 * seconds),
            )

    parts = await asyncio.gather(*(one() for _ in range(streams)))
    total = StreamRun(f"{streams} streams newest first, 1 in flight each", rate_hz, seconds)
    for part in parts:
        total.sent += part.sent
        total.answered += part.answered
        total.superseded += part.superseded
        total.errors += part.errors
        total.missing += part.missing
        total.answered_in_window += part.answered_in_window
    return total


async def unloaded_ms(channel: grpc.aio.Channel, n: int) -> dict:
    stub = pb_grpc.PredictorStub(channel)
    request = standard_request()
    for _ in range(10):  # warm-up
        await stub.Predict(request, timeout=30)
    times = []
    for _ in range(n):
        t = time.perf_counter()
        await stub.Predict(request, timeout=30)
        times.append((time.perf_counter() - t) * 1000.0)
    return {"requests": n, "p50_ms": pct(times, 50), "p99_ms": pct(times, 99)}


async def bench(target: str, args: argparse.Namespace) -> dict:
    field_bytes = request_field(standard_request())
    async with grpc.aio.insecure_channel(target) as channel:
        unloaded = await unloaded_ms(channel, args.unloaded_requests)
        print(f"unloaded unary Predict: p50 {unloaded['p50_ms']:.1f} ms", flush=True)
        full = await run_stream(
            channel,
            "in order, kept full",
            rate_hz=None,
            seconds=args.capacity_seconds,
            stream_options=None,
            request=field_bytes,
            drain_s=1.0,
            max_unanswered=16,  # the server's window of 8, and as many on their way
        )
        capacity = full.answered_in_window / full.seconds
        print(f"capacity (one in-order stream kept full): {capacity:.1f} answers/s", flush=True)
        overload_hz = 2.0 * capacity
        runs = []
        for label, opts in (
            ("newest first, 1 in flight", options("newest first")),
            ("newest first, 2 in flight", options("newest first", 2)),
            ("in order", None),
        ):
            await asyncio.sleep(1.0)
            run = await run_stream(
                channel,
                label,
                rate_hz=overload_hz,
                seconds=args.seconds,
                stream_options=opts,
                request=field_bytes,
                drain_s=max(30.0, 3 * args.seconds),
            )
            runs.append(run.summary())
            print(line(runs[-1]), flush=True)
        await asyncio.sleep(1.0)
        fleet = await fleet_run(target, args.streams, overload_hz, args.seconds, field_bytes)
        runs.append(fleet.summary())
        print(line(runs[-1]), flush=True)
        paced = []
        for hz in (10.0, 30.0):
            for label, opts in (("newest first", options("newest first")), ("in order", None)):
                await asyncio.sleep(0.5)
                run = await run_stream(
                    channel, label, rate_hz=hz, seconds=args.paced_seconds, stream_options=opts, request=field_bytes
                )
                paced.append(run.summary())
                print(line(paced[-1]), flush=True)
    return {
        "unloaded": unloaded,
        "capacity": {"answers_per_s": capacity, "run": full.summary()},
        "overload_hz": overload_hz,
        "overload": runs,
        "paced": paced,
    }


def fmt(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def line(s: dict) -> str:
    return (
        f"{s['label']:<28} {fmt(s['rate_hz'])} Hz: sent {s['sent']}, answered {s['answered']} "
        f"({s['answered_per_s']:.1f}/s), superseded {s['superseded']}, errors {s['errors']}, "
        f"age p50 {fmt(s['age_p50_ms'])} ms p99 {fmt(s['age_p99_ms'])} ms"
    )


def goals(result: dict) -> list[str]:
    limit = 2.0 * result["unloaded"]["p50_ms"]
    capacity = result["capacity"]["answers_per_s"]
    serial = 1000.0 / result["unloaded"]["p50_ms"]  # one snapshot per call, calls back to back
    out = []
    for run in result["overload"]:
        if "newest first" not in run["label"]:
            continue
        age_ok = run["age_p50_ms"] is not None and run["age_p50_ms"] <= limit
        share = run["answered_per_s"] / capacity if capacity else 0.0
        out.append(
            f"{run['label']}: p50 age {fmt(run['age_p50_ms'])} ms against the goal of <= {limit:.1f} ms "
            f"(2x unloaded): {'met' if age_ok else 'NOT met'}; answered {run['answered_per_s']:.1f}/s, "
            f"{share:.0%} of the capacity of {capacity:.1f}/s ({run['answered_per_s'] / serial:.0%} of "
            f"{serial:.1f}/s, one unary call after another)"
        )
    return out


def markdown(result: dict, info: dict, args: argparse.Namespace) -> str:
    u, cap = result["unloaded"], result["capacity"]["answers_per_s"]
    rows = [
        "| run | rate (Hz) | sent | answered | answered/s | superseded | errors | age p50 (ms) | age p99 (ms) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s in [*result["overload"], *result["paced"]]:
        rows.append(
            f"| {s['label']} | {fmt(s['rate_hz'])} | {s['sent']} | {s['answered']} | {s['answered_per_s']:.1f} | "
            f"{s['superseded']} | {s['errors']} | {fmt(s['age_p50_ms'])} | {fmt(s['age_p99_ms'])} |"
        )
    in_order = next(s for s in result["overload"] if s["label"] == "in order")
    growth = ", ".join(f"{k}: {fmt(v, 0)}" for k, v in in_order["age_p50_ms_by_second_sent"].items())
    return "\n".join(
        [
            "# One gRPC stream under a perception loop",
            "",
            f"`python benchmarks/stream_bench.py --seconds {args.seconds:g} --paced-seconds {args.paced_seconds:g}` "
            f"on {machine.line(info)}; model `{Path(args.model).name}`. The server is `nhuman serve` with its defaults "
            f"({result['workers']} workers; a stream, one connection, stays with one of them), the client "
            "one asyncio process on the same machine speaking the raw `StreamPredict` wire; every message is the "
            "standard scene (10 people + a robot with one plan, 20 samples, horizon 12). Age: from the tick that "
            "produced a snapshot to its answer.",
            "",
            f"- Unloaded unary `Predict`: p50 {u['p50_ms']:.1f} ms, p99 {u['p99_ms']:.1f} ms ({u['requests']} calls).",
            f"- Capacity, one in-order stream kept full: {cap:.1f} answers/s; the overload runs send "
            f"{result['overload_hz']:.1f} Hz (2x) for {args.seconds:g} s.",
            "",
            *rows,
            "",
            "In order, p50 age of the snapshots sent in each second of the overload run (s: ms): " + growth + ".",
            "",
            "Goals (newest first: p50 age <= 2x the unloaded latency, answers at the capacity):",
            "",
            *(f"- {g}" for g in goals(result)),
            "",
        ]
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="overload runs: seconds of sending at 2x capacity")
    parser.add_argument("--paced-seconds", type=float, default=10.0, help="seconds of each 10 Hz and 30 Hz loop")
    parser.add_argument("--capacity-seconds", type=float, default=5.0, help="seconds of the capacity run")
    parser.add_argument("--unloaded-requests", type=int, default=50)
    parser.add_argument("--streams", type=int, default=4, help="streams of the fleet run, sharing the overload rate")
    parser.add_argument("--model", type=Path, default=default_model_path())
    parser.add_argument("--results", type=Path, default=None, help="folder of stream.md and stream.json")
    args = parser.parse_args()
    info = machine.describe()
    server = Server(args.model)
    try:
        result = asyncio.run(bench(server.grpc, args))
    finally:
        server.stop()
    result["machine"] = info
    result["workers"] = worker_count(Settings())  # what the server ran, as the results file says
    results = args.results or machine.results_dir()
    results.mkdir(parents=True, exist_ok=True)
    (results / "stream.json").write_text(json.dumps(result, indent=2) + "\n")
    (results / "stream.md").write_text(markdown(result, info, args))
    print("\n".join(goals(result)))
    print(f"wrote {results / 'stream.md'}")
    errors = sum(s["errors"] for s in [*result["overload"], *result["paced"]])
    sys.exit(1 if errors else 0)


if __name__ == "__main__":
    main()
