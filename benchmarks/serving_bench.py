"""Served throughput at 32 clients against the model's own rate in process: prints a table, writes results.

    python benchmarks/serving_bench.py [--seconds 10] [--clients 32] [--rounds 3]

The standard scene (10 people + a robot with one plan, 20 samples, horizon 12). In process:
scenes per second of one model call handed ``--clients`` such scenes (validated, batched,
predicted and unpacked, no transport), measured before, between and after the served runs.
Served: ``nhuman serve`` with its default settings (a worker per CPU) in ``--rounds`` rounds
of both transports in turn, and with one worker once,
loaded by generators that take almost no CPU from the server on a 2-core machine: `wrk`
(HTTP/1.1, ``--clients`` keep-alive connections) and `h2load` from nghttp2 (gRPC unary
calls: HTTP/2 POSTs of the length-prefixed protobuf, ``--clients`` connections with one
call in flight each). Each
generator's CPU time is reported, the server's, and how busy its model threads were. Goal:
served >= 90% of in process over both transports, the median of the
default's rounds (one 10 s run moves by a few percent with this VM's speed).

Where the difference goes, measured in the same run: the same scenes through the predictor's
batcher and worker threads from 32 coroutines in this process (no transport), and each
transport alone, against `cached_answer_server.py` (the service with every model call
answered at once from one cached answer): requests a second and the server's CPU
milliseconds per request.

Needs `wrk` and `h2load` (Debian: ``apt install wrk nghttp2-client``).
Writes benchmarks/results/<cpu family>/serving.{json,md}.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import grpc
import httpx
import numpy as np
import orjson

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import machine  # noqa: E402  (benchmarks/, the script's folder)
from service_bench import ServerProcess, standard_scene  # noqa: E402

from service.gen.nhuman.v1 import predictor_pb2_grpc as pb_grpc  # noqa: E402
from service.http_app import to_query  # noqa: E402
from service.predictor import Predictor  # noqa: E402
from service.settings import Settings, default_model_path  # noqa: E402
from service.testing import grpc_request  # noqa: E402
from service.workers import worker_count  # noqa: E402

RESULTS = machine.results_dir()
GOAL = 0.90
CACHED = "cached_answer_server.py"


def in_process(predictor: Predictor, clients: int, seconds: float) -> float:
    """Scenes per second of model calls of ``clients`` standard scenes, back to back."""
    queries = [to_query(orjson.dumps(standard_scene(seed=i))) for i in range(clients)]
    rates = []
    until = time.perf_counter() + seconds
    while time.perf_counter() < until or len(rates) < 5:
        t = time.perf_counter()
        jobs = [predictor.prepare(q) for q in queries]
        predictor._run(jobs)
        rates.append(clients / (time.perf_counter() - t))
    return float(np.median(rates))


def through_batcher(model: Path, clients: int, seconds: float) -> float:
    """Scenes per second of ``clients`` coroutines each predicting standard scenes one after
    another through `Predictor.predict` (the batcher and the worker threads of `nhuman
    serve`, its default settings), in this process: no transport."""
    queries = [to_query(orjson.dumps(standard_scene(seed=i))) for i in range(clients)]

    async def run() -> float:
        predictor = Predictor(Settings(model=model))
        await predictor.start()
        try:
            assert await predictor.wait_loaded(120), predictor.error
            counts = [0] * clients

            async def client(i: int, until: float) -> None:
                while time.perf_counter() < until:
                    await predictor.predict(queries[i])
                    counts[i] += 1

            await asyncio.gather(*(client(i, time.perf_counter() + seconds / 4) for i in range(clients)))  # warm
            counts = [0] * clients
            started = time.perf_counter()
            await asyncio.gather(*(client(i, started + seconds) for i in range(clients)))
            return sum(counts) / (time.perf_counter() - started)
        finally:
            await predictor.stop()

    return asyncio.run(run())


def _generate(command: list[str]) -> tuple[str, float]:
    """Run a load generator to its end: its stdout, and the CPU seconds it used."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = subprocess.run(command, check=True, capture_output=True, text=True).stdout
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return out, (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)


def run_wrk(url: str, body: bytes, clients: int, seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        script = Path(tmp) / "post.lua"
        (Path(tmp) / "body.json").write_bytes(body)
        script.write_text(
            'wrk.method = "POST"\n'
            'wrk.headers["Content-Type"] = "application/json"\n'
            f'local f = io.open("{tmp}/body.json", "rb")\nwrk.body = f:read("*a")\nf:close()\n'
        )
        out, cpu = _generate(["wrk", "-t1", f"-c{clients}", f"-d{seconds:g}s", "-s", str(script), f"{url}/predict"])
    rate = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))
    bad = re.search(r"Non-2xx or 3xx responses:\s+(\d+)", out)
    errors = re.search(r"Socket errors:.*", out)
    return {
        "scenes_per_s": rate,
        "non_2xx": int(bad.group(1)) if bad else 0,
        "socket_errors": errors.group(0) if errors else None,
        "generator_cpu_cores": cpu / seconds,
    }


def run_h2load(target: str, message: bytes, clients: int, seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "call.bin"
        data.write_bytes(b"\x00" + len(message).to_bytes(4, "big") + message)  # gRPC's message frame
        headers = ["-H", "content-type: application/grpc", "-H", "te: trailers"]
        url = f"http://{target}/nhuman.v1.Predictor/Predict"
        out, cpu = _generate(
            ["h2load", "-c", str(clients), "-m", "1", "-D", f"{seconds:g}", "-d", str(data), *headers, url]
        )
    rate = float(re.search(r"finished in [\d.]+\w*, ([\d.]+) req/s", out).group(1))
    codes = re.search(r"status codes: (\d+) 2xx, (\d+) 3xx, (\d+) 4xx, (\d+) 5xx", out)
    done = re.search(r"requests: \d+ total, \d+ started, (\d+) done, (\d+) succeeded, (\d+) failed, (\d+) errored", out)
    return {
        "scenes_per_s": rate,
        "non_2xx": sum(int(codes.group(i)) for i in (2, 3, 4)) if codes else None,
        "failed": int(done.group(3)) + int(done.group(4)) if done else None,
        "generator_cpu_cores": cpu / seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="seconds per load run")
    parser.add_argument("--clients", type=int, default=32)
    parser.add_argument(
        "--rounds", type=int, default=3, help="served runs per transport with the default settings (goal: their median)"
    )
    parser.add_argument("--model", type=Path, default=None, help="artifact (default: the shipped one)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="an internal setting")
    args = parser.parse_args()
    for tool in ("wrk", "h2load"):
        if shutil.which(tool) is None:
            raise SystemExit(f"serving_bench: {tool} is not installed (apt install wrk nghttp2-client)")
    model = args.model or default_model_path()
    body = orjson.dumps(standard_scene())
    message = grpc_request(standard_scene()).SerializeToString()
    predictor = Predictor(Settings(model=model))
    predictor.load()
    # In process before, between and after the served runs (the server idle meanwhile): each
    # served run is set against the mean of the two around it, as this VM's speed drifts.
    reference = [in_process(predictor, args.clients, args.seconds / 2)]
    batcher_rate = through_batcher(model, args.clients, args.seconds / 2)
    reference.append(in_process(predictor, args.clients, args.seconds / 2))
    internal = dict(kv.split("=", 1) for kv in args.set)
    runs = {
        "HTTP (wrk)": lambda srv: run_wrk(srv.http, body, args.clients, args.seconds),
        "gRPC (h2load)": lambda srv: run_h2load(srv.grpc, message, args.clients, args.seconds),
    }
    workers = worker_count(Settings(**internal))
    served = {}
    # The default (a worker per CPU) in --rounds rounds of both transports in turn, then one
    # worker once: the same transports, side by side.
    for count in dict.fromkeys((workers, 1)):
        rounds = args.rounds if count == workers else 1
        server = ServerProcess(model, batching=True, internal={**internal, "workers": str(count)})
        try:
            with grpc.insecure_channel(server.grpc) as channel:  # the frame h2load sends is a valid call
                reply = pb_grpc.PredictorStub(channel).Predict(grpc_request(standard_scene()), timeout=30)
                assert reply.predictions, "empty gRPC answer"
            for turn, (transport_name, run) in itertools.product(range(rounds), runs.items()):
                name = transport_name + (f", {count} worker" if count != workers else "")
                name += f", {turn + 1}/{rounds}" if rounds > 1 else ""
                run(server)  # warm: the first seconds fill the batcher's and the allocator's pools
                served[name] = _with_cpu(server, run)
                served[name]["workers"] = count
                served[name]["transport"] = transport_name
                reference.append(in_process(predictor, args.clients, args.seconds / 2))
                served[name]["in_process_scenes_per_s"] = (reference[-2] + reference[-1]) / 2
                served[name]["ratio"] = served[name]["scenes_per_s"] / served[name]["in_process_scenes_per_s"]
                print(f"{name}: {served[name]['scenes_per_s']:.0f} scenes/s, {served[name]['ratio']:.0%}", flush=True)
        finally:
            server.stop()
    transport = {}
    server = ServerProcess(model, batching=True, internal=internal, launcher=Path(__file__).with_name(CACHED))
    try:
        for name, run in runs.items():
            run(server)
            transport[name] = _with_cpu(server, run)
            print(f"{name} alone: {transport[name]['scenes_per_s']:.0f} requests/s", flush=True)
    finally:
        server.stop()
    median = {
        t: float(np.median([r["ratio"] for r in served.values() if r["transport"] == t and r["workers"] == workers]))
        for t in runs
    }
    batcher_reference = (reference[0] + reference[1]) / 2
    summary = {
        "machine": machine.describe(),
        "model": model.name,
        "clients": args.clients,
        "seconds": args.seconds,
        "in_process_scenes_per_s": reference,
        "served": served,
        "through_batcher": {
            "scenes_per_s": batcher_rate,
            "in_process_scenes_per_s": batcher_reference,
            "ratio": batcher_rate / batcher_reference,
        },
        "transport_alone": transport,
        "workers": workers,
        "goal_ratio": GOAL,
        "rounds": args.rounds,
        "median_ratio": median,
    }
    (RESULTS / "serving.json").write_text(json.dumps(summary, indent=1) + "\n")
    write_markdown(summary)
    print((RESULTS / "serving.md").read_text())


def _cpu_ticks() -> list[int]:
    """The machine's CPU time by kind (/proc/stat: user, nice, system, idle, iowait, irq, softirq, steal)."""
    return [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]


_OUTCOME = re.compile(r'^nhuman_requests_total\{code="(\w+)",transport="(\w+)"\} ([-\d.e+]+)$', re.M)


_CALLS = re.compile(r"^nhuman_(model_seconds_sum|model_seconds_count|batch_size_sum) ([-\d.e+]+)$", re.M)


def _outcomes(server: ServerProcess) -> tuple[dict[str, float], dict[str, float]]:
    """From ``GET /metrics``: the server's request counts by outcome ("transport code"), and
    its model calls' count, summed duration and summed size."""
    text = httpx.get(f"{server.http}/metrics", timeout=10).text
    counts = {f"{transport} {code}": float(n) for code, transport, n in _OUTCOME.findall(text)}
    return counts, {name: float(n) for name, n in _CALLS.findall(text)}


def _with_cpu(server: ServerProcess, run: Callable[[ServerProcess], dict]) -> dict:
    """``run(server)``'s result, with the server's CPU over it (cores, ms per request) and the
    requests it answered with an error: h2load counts HTTP statuses only, and a gRPC error
    comes in an HTTP 200 (its code is in the trailers), so the server's own counts are read.
    Calls still open when the generator stops (gRPC CANCELLED, HTTP 499) are not errors."""
    before, calls_before = _outcomes(server)
    cpu, started, ticks = server.cpu_seconds(), time.perf_counter(), _cpu_ticks()
    result = run(server)
    cpu, wall = server.cpu_seconds() - cpu, time.perf_counter() - started
    after, calls_after = _outcomes(server)
    calls = {k: v - calls_before.get(k, 0.0) for k, v in calls_after.items()}
    # Model calls running on average (of model_concurrency) and requests per call.
    result["model_calls_running"] = calls.get("model_seconds_sum", 0.0) / wall
    result["mean_batch"] = calls.get("batch_size_sum", 0.0) / max(1.0, calls.get("model_seconds_count", 0.0))
    result["server_errors"] = {
        k: int(v - before.get(k, 0.0))
        for k, v in after.items()
        if v > before.get(k, 0.0) and not k.endswith((" OK", " 200", " CANCELLED", " 499"))
    }
    ticks = [b - a for a, b in zip(ticks, _cpu_ticks(), strict=True)]
    result["server_cpu_cores"] = cpu / wall
    result["machine_idle_share"] = (ticks[3] + ticks[4]) / max(1, sum(ticks))  # idle + iowait
    result["machine_steal_share"] = ticks[7] / max(1, sum(ticks))  # the hypervisor's: not ours to use
    result["server_cpu_ms_per_request"] = 1000 * cpu / max(1.0, result["scenes_per_s"] * wall)
    return result


def write_markdown(s: dict) -> None:
    ref = ", ".join(f"{r:.0f}" for r in s["in_process_scenes_per_s"])
    lines = [
        "# Served against in process (`benchmarks/serving_bench.py`)",
        "",
        f"{machine.line(s['machine'])}. Model `{s['model']}`, `nhuman serve` with its default settings "
        f"({s['workers']} workers: one per CPU; {s['rounds']} rounds of both transports in turn), and with one "
        "worker; "
        f"standard scene (10 people + robot, 20 samples, horizon 12); {s['clients']} clients, "
        f"{s['seconds']:g} s per run after a warm-up run. In process: one model call of {s['clients']} scenes, "
        f"back to back, at the start, after the batcher run, and after each served run ({ref} scenes/s); "
        "each served run against the mean of the two around it.",
        "",
        "| transport (generator) | served scenes/s | in process scenes/s | served / in process | errors | "
        "generator CPU (cores) | server CPU (cores) | machine idle | VM steal | model calls running | "
        "requests per call |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in s["served"].items():
        errors = (r.get("non_2xx") or 0) + (r.get("failed") or 0) + sum(r.get("server_errors", {}).values())
        lines.append(
            f"| {name} | {r['scenes_per_s']:.0f} | {r['in_process_scenes_per_s']:.0f} | {r['ratio']:.0%} | {errors} | "
            f"{r['generator_cpu_cores']:.2f} | {r['server_cpu_cores']:.2f} | {r['machine_idle_share']:.0%} | "
            f"{r['machine_steal_share']:.0%} | {r['model_calls_running']:.2f} | {r['mean_batch']:.1f} |"
        )
    b = s["through_batcher"]
    verdicts = [
        f"{t} {ratio:.1%} ({'met' if ratio >= s['goal_ratio'] else 'missed'})" for t, ratio in s["median_ratio"].items()
    ]
    lines += [
        "",
        f"Goal: served >= {s['goal_ratio']:.0%} of in process with the default settings, the median of its "
        f"{s['rounds']} rounds per transport: " + "; ".join(verdicts) + ".",
        "",
        "Model calls running: the server's model threads busy with a call, on average, summed over its "
        "workers (one call at a time in each of several workers, two in a lone one); requests per call: the "
        "batches they got (the server's `/metrics`).",
        "",
        "Where the difference goes:",
        "",
        f"- Through the batcher without a transport ({s['clients']} coroutines calling `Predictor.predict` in "
        f"one process, the server's default settings): {b['scenes_per_s']:.0f} scenes/s, {b['ratio']:.0%} of "
        f"in process ({b['in_process_scenes_per_s']:.0f}).",
        "- Each transport alone (`benchmarks/cached_answer_server.py`, default settings: the service with every "
        "model call answered at once from one cached answer; parsing, validation, batching, encoding and "
        "sockets its own):",
        "",
        "| transport (generator) | requests/s | errors | server CPU (cores) | server CPU ms per request |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, r in s["transport_alone"].items():
        errors = (r.get("non_2xx") or 0) + (r.get("failed") or 0) + sum(r.get("server_errors", {}).values())
        lines.append(
            f"| {name} | {r['scenes_per_s']:.0f} | {errors} | {r['server_cpu_cores']:.2f} | "
            f"{r['server_cpu_ms_per_request']:.2f} |"
        )
    lines.append("")
    (RESULTS / "serving.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
