"""Bounded load test of `nhuman serve`: mixed HTTP and gRPC-stream clients, every answer checked.

The server is its own process (``python -m service serve`` with the shipped model, on
127.0.0.1); the clients are one asyncio process on the same machine (`tests/load.py`: each
client alternates between an HTTP request and a message on its own gRPC stream, closed
loop, over five scenes with fixed seeds, each answer compared with that scene's reference
answer, taken from the same server process unloaded before its runs). It runs, in about two to three minutes:

1. 1, 8, 32 and 64 concurrent clients: p50 / p99 latency, answers per second, outcomes;
2. 10,000 requests at 32 clients while the server's RSS is sampled: first-1000 vs
   last-1000 mean RSS and the slope (MB per 1000 requests) after the first 1000;
3. 64 clients against a server with ``NHUMAN_QUEUE_MAX=4``: past capacity, answers or
   deliberate 503 / RESOURCE_EXHAUSTED, counted.

Anything else (a wrong answer, another status, a broken stream) is an error and printed.

    .venv/bin/python benchmarks/load_bench.py [--memory-requests 10000] [--model PATH]

Writes benchmarks/results/<cpu family>/load.md and benchmarks/results/load.json; exits 1 on any error.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import machine  # noqa: E402  (benchmarks/, the script's folder)

from service.settings import GLIBC_MALLOC_ENV, Settings, default_model_path  # noqa: E402
from service.workers import worker_count  # noqa: E402
from tests.load import load_scenes, references, run_load  # noqa: E402

RESULTS = machine.results_dir()
LEVELS = ((1, 200), (8, 600), (32, 800), (64, 1000))  # clients, requests
_LISTENING = re.compile(r"serving HTTP on http://127\.0\.0\.1:(\d+) and gRPC on 127\.0\.0\.1:(\d+)")


class Server:
    """``python -m service serve`` on free ports of 127.0.0.1, until `stop`."""

    def __init__(self, model: Path, env: dict[str, str] | None = None) -> None:
        env = {**os.environ, **GLIBC_MALLOC_ENV, "NHUMAN_HOST": "127.0.0.1", **(env or {})}
        command = [sys.executable, "-m", "service", "serve", "--http-port", "0", "--grpc-port", "0"]
        self.proc = subprocess.Popen(
            [*command, "--model", str(model)], cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True
        )
        seen = ""
        while (match := _LISTENING.search(seen)) is None:
            line = self.proc.stderr.readline()
            if not line:
                raise RuntimeError(f"server exited before listening:\n{seen}")
            seen += line
        self._drain = threading.Thread(target=self.proc.stderr.read, daemon=True)
        self._drain.start()
        self.http, self.grpc = f"http://127.0.0.1:{match.group(1)}", f"127.0.0.1:{match.group(2)}"
        deadline = time.monotonic() + 120
        while httpx.get(f"{self.http}/readyz").status_code != 200:
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise RuntimeError("server never became ready")
            time.sleep(0.1)

    def rss_mb(self, field: str = "VmRSS") -> float:
        """Summed over the server's processes (supervisor and workers)."""
        return machine.tree_memory_mb(self.proc.pid, field)

    def stop(self) -> int:
        self.proc.terminate()
        code = self.proc.wait(60)
        self._drain.join(5)
        return code


class RssSampler:
    """Samples (seconds since start, requests answered so far, server RSS in MB) every
    ``interval`` seconds; ``count`` says how many are answered (default: the ``answered``
    attribute, which the caller sets)."""

    def __init__(self, server: Server, interval: float = 0.1, count: Callable[[], int] | None = None) -> None:
        self.server, self.interval = server, interval
        self.answered = 0
        self._count = count or (lambda: self.answered)
        self.samples: list[tuple[float, int, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._start = time.monotonic()

    def _sample(self) -> None:
        self.samples.append((time.monotonic() - self._start, self._count(), self.server.rss_mb()))

    def _run(self) -> None:
        while not self._stop.is_set():
            self._sample()
            self._stop.wait(self.interval)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self._sample()

    def summary(self, total: int) -> dict:
        done = np.array([s[1] for s in self.samples], dtype=float)
        rss = np.array([s[2] for s in self.samples])
        first, last = rss[done <= 1000], rss[done >= total - 1000]
        after = done >= 1000

        def slope(mask: np.ndarray) -> float:
            return float(np.polyfit(done[mask] / 1000.0, rss[mask], 1)[0]) if mask.sum() >= 3 else float("nan")

        return {
            "requests": total,
            "samples": len(self.samples),
            "first_1000_mean_mb": float(first.mean()),
            "last_1000_mean_mb": float(last.mean()),
            "min_mb": float(rss.min()),
            "max_mb": float(rss.max()),
            "slope_mb_per_1000_requests": slope(after),
            "slope_second_half_mb_per_1000_requests": slope(done >= total / 2),
            "peak_vmhwm_mb": self.server.rss_mb("VmHWM"),
        }


def run(server: Server, clients: int, requests: int, refs, scenes, **kw) -> dict:
    result = asyncio.run(
        run_load(server.http, server.grpc, clients=clients, requests=requests, scenes=scenes, refs=refs, **kw)
    )
    return result.summary()


def line(label: str, s: dict) -> str:
    p50 = "-" if s["p50_ms"] is None else f"{s['p50_ms']:.1f}"
    p99 = "-" if s["p99_ms"] is None else f"{s['p99_ms']:.1f}"
    return (
        f"| {label} | {s['clients']} | {s['requests']} | {s['ok']} | {s['overloaded']} | {s['mismatches']} | "
        f"{s['errors']} | "
        f"{p50} | {p99} | {s['ok_per_s']:.1f} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=default_model_path(), help="artifact (default: the shipped one)")
    parser.add_argument("--memory-requests", type=int, default=10_000, help="requests of the memory run")
    parser.add_argument("--memory-clients", type=int, default=32)
    parser.add_argument("--overload-queue-max", type=int, default=4)
    parser.add_argument("--precision", default=None, help="NHUMAN_PRECISION of the servers (default: theirs)")
    parser.add_argument("--out", default="load", help="OUT.md and OUT.json in benchmarks/results/<cpu family>/")
    parser.add_argument("--scale", type=float, default=1.0, help="scales the requests of the level and overload runs")
    args = parser.parse_args()
    scenes = load_scenes()
    load_before = os.getloadavg()
    started = time.monotonic()
    rows, errors = [], []

    env = {} if args.precision is None else {"NHUMAN_PRECISION": args.precision}
    server = Server(args.model, {**env, "NHUMAN_QUEUE_MAX": "256"})
    try:
        refs = asyncio.run(references(server.http, server.grpc, scenes))
        ready_info = httpx.get(f"{server.http}/model").json()
        rss_start = server.rss_mb()
        for clients, requests in LEVELS:
            s = run(server, clients, int(requests * args.scale), refs, scenes, max_seconds=30)
            s["config"] = "queue_max=256"
            rows.append(s)
            errors += s["first_errors"]
            print(line("load", s), flush=True)
        sampler = RssSampler(server)

        def progress(n: int) -> None:
            sampler.answered = n

        with sampler:
            mem = run(
                server, args.memory_clients, args.memory_requests, refs, scenes, max_seconds=300, progress=progress
            )
        mem["config"] = "queue_max=256"
        errors += mem["first_errors"]
        memory = sampler.summary(mem["requests"])
        memory["rss_at_start_mb"] = rss_start
        print(line("memory", mem), flush=True)
        print(json.dumps(memory), flush=True)
    finally:
        exit_code = server.stop()

    overload_server = Server(args.model, {**env, "NHUMAN_QUEUE_MAX": str(args.overload_queue_max)})
    try:
        refs = asyncio.run(references(overload_server.http, overload_server.grpc, scenes))
        overload = run(overload_server, 64, int(1600 * args.scale), refs, scenes, max_seconds=30)
        overload["config"] = f"queue_max={args.overload_queue_max}"
        errors += overload["first_errors"]
        print(line("overload", overload), flush=True)
    finally:
        overload_exit = overload_server.stop()
    runs = [*rows, mem, overload]
    error_count = sum(r["errors"] for r in runs)
    mismatch_count = sum(r["mismatches"] for r in runs)
    precision = ready_info.get("precision", "float32")
    load_after = os.getloadavg()
    total_s = time.monotonic() - started

    summary = {
        "machine": machine.line(),
        "model": str(args.model),
        "load_average_1m_before_after": [round(load_before[0], 2), round(load_after[0], 2)],
        "total_seconds": round(total_s, 1),
        "scenes": "standard (10 people + robot, 1 plan, 20 samples, h12); 2 people + robot; "
        "4 + robot with 3 plans (10 samples, h8); 6 unconditioned; 8 + robot, 2 plans, most likely",
        "levels": rows,
        "memory_run": {**mem, "rss": memory},
        "overload": overload,
        "server_exit_codes": [exit_code, overload_exit],
        "precision": precision,
        "mismatches": mismatch_count,
        "max_mismatch_m": max(r["max_mismatch_m"] for r in runs),
        "errors": error_count,
        "first_errors": errors[:20],
        "workers": worker_count(Settings()),  # what the servers ran (they inherit this environment)
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{args.out}.json").write_text(json.dumps(summary, indent=1) + "\n")
    head = (
        "| run | clients | requests | ok | 503 / RESOURCE_EXHAUSTED | other answer | errors | p50 ms | p99 ms "
        "| ok answers/s |"
    )
    lines = [
        "# Load test (`benchmarks/load_bench.py" + "".join(f" {a}" for a in sys.argv[1:]) + "`)",
        "",
        f"Machine: {summary['machine']}; 1-minute load average before / after: {load_before[0]:.2f} / "
        f"{load_after[0]:.2f} (2 cores shared with other work). Server: `python -m service serve` with its defaults "
        f"({summary['workers']} worker(s), each 1 torch thread, batching on), model `{args.model.name}`; "
        "clients: one asyncio process on the same "
        f"machine, each alternating an HTTP request (`clients.AsyncClient`) and a message on its own gRPC "
        f"stream (`clients.AsyncGrpcClient.stream`), closed loop, no retries. Whole run: {total_s:.0f} s.",
        "",
        f"Scenes (fixed seeds, each answer compared with its reference): {summary['scenes']}.",
        "",
        head,
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        *(line("load, queue_max 256", r) for r in rows),
        line("memory, queue_max 256", mem),
        line(f"overload, queue_max {args.overload_queue_max}", overload),
        "",
        f"Memory over {memory['requests']} requests at {args.memory_clients} clients (server VmRSS, summed over "
        "its processes, sampled every "
        f"0.1 s, {memory['samples']} samples): first 1000 requests {memory['first_1000_mean_mb']:.1f} MB, last 1000 "
        f"{memory['last_1000_mean_mb']:.1f} MB, slope after the first 1000 "
        f"{memory['slope_mb_per_1000_requests']:+.3f} MB per 1000 requests, over the second half "
        f"{memory['slope_second_half_mb_per_1000_requests']:+.3f} (range {memory['min_mb']:.1f}-"
        f"{memory['max_mb']:.1f} MB; peak VmHWM {memory['peak_vmhwm_mb']:.1f} MB).",
        "",
        "Other answer: a well-formed answer whose numbers differ from the same server's unloaded answer to the "
        f"same request and seed by more than 1e-4 m: {mismatch_count} in all, at most "
        f"{summary['max_mismatch_m'] * 1000:.2f} mm (decoder precision: {precision})."
        + ("" if not mismatch_count else " First: " + "; ".join(m for r in runs for m in r["first_mismatches"][:1])),
        "",
        f"Errors (anything but a correct answer or a deliberate refusal): {error_count}."
        + ("" if not errors else " First: " + "; ".join(errors[:5])),
        f"Server exit codes after SIGTERM: {exit_code}, {overload_exit}.",
        "",
    ]
    (RESULTS / f"{args.out}.md").write_text("\n".join(lines))
    print("\n".join(lines))
    sys.exit(1 if error_count or mismatch_count else 0)


if __name__ == "__main__":
    main()
