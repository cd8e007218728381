"""End-to-end latency and throughput of `nhuman serve` over HTTP and gRPC.

For the standard scene (10 people + a conditioning robot with one plan, 20 samples,
horizon 12) it measures, with 1, 8 and 32 concurrent clients, with and without
cross-request batching: p50 / p99 latency as the client sees it, throughput in scenes
per second, the mean batch size, and the server's peak resident memory (VmHWM). The
in-process model time of the same scene is measured first, for reference.

The server runs as its own process (``python -m service serve``, one worker:
``NHUMAN_WORKERS=1``) so its memory is its own; the clients are one asyncio process on the
same machine (on 2 cores they compete with the server: the numbers are what one box does,
clients included). HTTP clients are a
minimal keep-alive HTTP/1.1 connection each (`_Http1`), gRPC clients share one channel.

    .venv/bin/python benchmarks/service_bench.py [--seconds 5] [--model PATH]

Writes benchmarks/results/<cpu family>/service.md and benchmarks/results/service.json.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
import orjson

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import machine  # noqa: E402  (benchmarks/, the script's folder)

from service.gen.nhuman.v1 import predictor_pb2_grpc as pb_grpc  # noqa: E402
from service.http_app import to_query  # noqa: E402
from service.predictor import Predictor  # noqa: E402
from service.settings import GLIBC_MALLOC_ENV, Settings, default_model_path  # noqa: E402
from service.testing import export_test_model, grpc_request, scene_body  # noqa: E402

RESULTS = machine.results_dir()
CLIENTS = (1, 8, 32)
_LISTENING = re.compile(r"serving HTTP on http://127\.0\.0\.1:(\d+) and gRPC on 127\.0\.0\.1:(\d+)")


def standard_scene(seed: int = 0) -> dict:
    return scene_body(agents=10, plans=1, horizon=12, num_samples=20, seed=seed, rng_seed=0)


def model_time(model: Path, n: int = 100) -> dict:
    """In-process: validation + featurisation + network, no transport; then per-scene time of
    one model call over 1, 8 and 32 scenes (what batching can gain at best)."""
    predictor = Predictor(Settings(model=model))
    predictor.load()
    query = to_query(orjson.dumps(standard_scene()))
    times = []
    for _ in range(n):
        t = time.perf_counter()
        predictor.predict_now(query)
        times.append(time.perf_counter() - t)
    jobs = [predictor.prepare(to_query(orjson.dumps(standard_scene(seed=i)))) for i in range(32)]
    per_scene = {}
    for size in (1, 8, 32):
        calls = []
        for _ in range(max(3, 64 // size)):
            t = time.perf_counter()
            predictor._run(jobs[:size])
            calls.append(time.perf_counter() - t)
        per_scene[size] = 1000 * float(np.median(calls)) / size
    return {
        "p50_ms": 1000 * float(np.percentile(times, 50)),
        "p99_ms": 1000 * float(np.percentile(times, 99)),
        "ms_per_scene_by_batch": per_scene,
    }


class ServerProcess:
    def __init__(
        self, model: Path, batching: bool, internal: dict[str, str] | None = None, launcher: Path | None = None
    ) -> None:
        """``launcher``: a script run instead of ``python -m service.testing`` (same arguments)."""
        env = {
            **os.environ,
            **GLIBC_MALLOC_ENV,
            "NHUMAN_HOST": "127.0.0.1",
            "NHUMAN_BATCHING": "true" if batching else "false",
            "NHUMAN_QUEUE_MAX": "1024",
        }
        sets = [arg for k, v in (internal or {}).items() for arg in ("--set", f"{k}={v}")]
        start = [str(launcher)] if launcher is not None else ["-m", "service.testing"]
        cmd = [sys.executable, *start, "serve", *sets, "--http-port", "0", "--grpc-port", "0"]
        cmd += ["--model", str(model)]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
        lines = []
        while (match := _LISTENING.search("".join(lines))) is None:
            line = self.proc.stderr.readline()
            if not line:
                raise RuntimeError("server exited:\n" + "".join(lines))
            lines.append(line)
        self._drain = threading.Thread(target=self.proc.stderr.read, daemon=True)
        self._drain.start()
        self.http = f"http://127.0.0.1:{match.group(1)}"
        self.grpc = f"127.0.0.1:{match.group(2)}"
        for _ in range(600):
            if httpx.get(f"{self.http}/readyz").status_code == 200:
                return
            time.sleep(0.05)
        raise RuntimeError("server never became ready")

    def cpu_seconds(self) -> float:
        """User and system CPU time the server (its workers included) has used so far."""
        return machine.tree_cpu_seconds(self.proc.pid)

    def peak_rss_mb(self) -> float:
        """Each process's peak RSS, summed over the server's processes (supervisor and workers)."""
        return machine.tree_memory_mb(self.proc.pid, "VmHWM")

    def stop(self) -> int:
        self.proc.terminate()
        code = self.proc.wait(60)
        self._drain.join(5)
        self.proc.stderr.close()
        return code


class _Http1:
    """A minimal HTTP/1.1 keep-alive connection for POST: the load generator shares the 2 cores
    with the server, and httpx's own cost per request (profiled: the server's event loop sat
    idle while 32 httpx clients could not send faster) capped what the server could show at
    32 clients. This one writes the request and reads the status, the headers and a
    Content-Length body (the service sends no chunked bodies). Like wrk, it does not parse
    the body: the batch size and the server's time come from the Server-Timing header (an
    orjson parse of the standard scene's 56 kB answer takes 1.1 ms, a quarter of a core at 300
    answers/s, taken from the server it measures)."""

    def __init__(self, url: str) -> None:
        host, port = url.removeprefix("http://").rsplit(":", 1)
        self.host, self.port = host, int(port)

    async def __aenter__(self) -> _Http1:
        self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.writer.close()
        await self.writer.wait_closed()

    async def post(self, path: str, body: bytes) -> tuple[int, bytes]:
        head = (
            f"POST {path} HTTP/1.1\r\nHost: {self.host}:{self.port}\r\n"
            f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n"
        )
        self.writer.write(head.encode() + body)
        status = int((await self.reader.readline()).split()[1])
        length = 0
        timing = b""
        while (line := await self.reader.readline()) not in (b"\r\n", b""):
            name, _, value = line.partition(b":")
            name = name.strip().lower()
            if name == b"content-length":
                length = int(value)
            elif name == b"server-timing":
                timing = value.strip()
            elif name == b"transfer-encoding":
                raise RuntimeError("chunked body")
        return status, timing, await self.reader.readexactly(length)


_SERVER_TIMING = re.compile(rb'total;dur=([\d.]+), batch;desc="(\d+)"')


async def _http_worker(url: str, body: bytes, until: float, out: list, batches: list) -> None:
    async with _Http1(url) as connection:
        while time.perf_counter() < until:
            t = time.perf_counter()
            status, timing, content = await connection.post("/predict", body)
            out.append(time.perf_counter() - t)
            if status != 200:
                raise RuntimeError(f"HTTP {status}: {content[:200]!r}")
            total, size = _SERVER_TIMING.search(timing).groups()
            batches.append((int(size), float(total)))


async def _grpc_worker(stub: pb_grpc.PredictorStub, request, until: float, out: list, batches: list) -> None:
    while time.perf_counter() < until:
        t = time.perf_counter()
        response = await stub.Predict(request, timeout=30)
        out.append(time.perf_counter() - t)
        batches.append((response.timing.batch_size, response.timing.total_ms))


SCENES = {
    "standard": lambda: standard_scene(seed=1),
    # A small scene (2 people + the robot, 40 rows): per-call overheads matter, batching pays.
    "small": lambda: scene_body(agents=2, plans=1, horizon=12, num_samples=20, seed=1, rng_seed=0),
}
RUNS = [("standard", c) for c in CLIENTS] + [("small", 32)]


async def load(server: ServerProcess, transport: str, clients: int, seconds: float, scene: str) -> dict:
    body = SCENES[scene]()
    latencies: list[float] = []
    batches: list[int] = []
    if transport == "http":
        raw = orjson.dumps(body)
        warm: list = []
        await asyncio.gather(
            *(_http_worker(server.http, raw, time.perf_counter() + 0.5, warm, []) for _ in range(clients))
        )
        start = time.perf_counter()
        until = start + seconds
        await asyncio.gather(*(_http_worker(server.http, raw, until, latencies, batches) for _ in range(clients)))
        elapsed = time.perf_counter() - start
    else:
        async with grpc.aio.insecure_channel(server.grpc) as channel:
            stub = pb_grpc.PredictorStub(channel)
            request = grpc_request(body)
            warm = []
            await asyncio.gather(
                *(_grpc_worker(stub, request, time.perf_counter() + 0.5, warm, []) for _ in range(clients))
            )
            start = time.perf_counter()
            until = start + seconds
            await asyncio.gather(*(_grpc_worker(stub, request, until, latencies, batches) for _ in range(clients)))
            elapsed = time.perf_counter() - start
    ms = np.asarray(latencies) * 1000
    return {
        "scene": scene,
        "transport": transport,
        "clients": clients,
        "requests": len(latencies),
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "scenes_per_s": len(latencies) / elapsed,
        "mean_batch": float(statistics.fmean(b for b, _ in batches)),
        "server_p50_ms": float(np.percentile([t for _, t in batches], 50)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="measured seconds per configuration")
    parser.add_argument(
        "--model", type=Path, default=None, help="artifact (default: the shipped one, else random weights)"
    )
    parser.add_argument(
        "--torch-threads", type=int, default=None, help="torch threads of the server (an internal constant)"
    )
    parser.add_argument(
        "--gain-rounds",
        type=int,
        default=3,
        help="repeated rounds (on, off, off, on) of the 32-client standard scene for the batching gain",
    )
    args = parser.parse_args()
    internal = {} if args.torch_threads is None else {"torch_threads": str(args.torch_threads)}
    # One worker: the A/Bs here (batching, model concurrency, decoder) are of one server process,
    # and the gRPC clients share one channel, i.e. one connection, which one worker serves.
    # The default's workers at 32 clients: serving_bench.py.
    internal["workers"] = "1"
    model = args.model or default_model_path()
    tmp = None
    if not model.is_file():  # timing does not depend on the weights
        tmp = tempfile.TemporaryDirectory()
        model = export_test_model(Path(tmp.name) / "random.pt")
    print(f"model: {model}")
    load_before = os.getloadavg()
    reference = model_time(model)
    print(f"in-process model time (standard scene): p50 {reference['p50_ms']:.2f} ms, p99 {reference['p99_ms']:.2f} ms")
    per_scene = reference["ms_per_scene_by_batch"]
    print("in-process ms per scene by scenes per call: " + ", ".join(f"{k}: {v:.2f}" for k, v in per_scene.items()))

    # Both servers stay up and every configuration runs on one, then on the other (the order
    # alternating), so that this VM's drifting speed weighs on batching on and off alike.
    rows = []
    servers = {True: ServerProcess(model, True, internal), False: ServerProcess(model, False, internal)}
    # The code A/B/C, one client: the default server (NHUMAN_PRECISION=auto: bfloat16 where the
    # native kernel runs), the native code in float32, and the TorchScript code (float32).
    ab_servers = {
        "default": servers[True],
        "native_float32": ServerProcess(model, True, {**internal, "precision": "float32"}),
        "torchscript_float32": ServerProcess(model, True, {**internal, "decoder": "torchscript"}),
    }
    # model_concurrency, 32 clients, batching on and off: the default (2 model calls at
    # once) against 1, timed in turns (A, B, B, A).
    one_call = {
        True: ServerProcess(model, True, {**internal, "model_concurrency": "1"}),
        False: ServerProcess(model, False, {**internal, "model_concurrency": "1"}),
    }
    concurrency_ab = {}
    gain_rounds: dict[str, list[float]] = {}
    default_info = httpx.get(f"{servers[True].http}/model").json()
    decoder_ab = {}
    try:
        turn = 0
        for transport in ("http", "grpc"):
            for scene, clients in RUNS:
                for batching in (True, False) if turn % 2 == 0 else (False, True):
                    row = asyncio.run(load(servers[batching], transport, clients, args.seconds, scene))
                    row["batching"] = batching
                    rows.append(row)
                    print(
                        f"{scene:8} {transport:5} batching={'on ' if batching else 'off'} clients={clients:3d} "
                        f"p50={row['p50_ms']:7.2f} ms p99={row['p99_ms']:7.2f} ms "
                        f"{row['scenes_per_s']:7.1f} scenes/s batch={row['mean_batch']:.1f} "
                        f"server p50={row['server_p50_ms']:.2f} ms",
                        flush=True,
                    )
                turn += 1
        for transport in ("http", "grpc"):
            p50: dict[str, list[float]] = {name: [] for name in ab_servers}
            for order in (list(ab_servers), list(reversed(ab_servers))):
                for name in order:
                    row = asyncio.run(load(ab_servers[name], transport, 1, args.seconds / 2, "standard"))
                    p50[name].append(row["p50_ms"])
            decoder_ab[transport] = {k: float(np.mean(v)) for k, v in p50.items()}
            print(
                f"decoder A/B, {transport}, 1 client: "
                + ", ".join(f"{k} {v:.2f} ms" for k, v in decoder_ab[transport].items())
            )
        # The batching gain once more, in rounds of on, off, off, on at 32 clients: this VM's
        # speed drifts within minutes, so one pair of runs is noisy; the median round is the figure.
        for transport in ("http", "grpc"):
            ratios = []
            for _ in range(args.gain_rounds):
                rate: dict[bool, list[float]] = {True: [], False: []}
                for batching in (True, False, False, True):
                    row = asyncio.run(load(servers[batching], transport, 32, args.seconds, "standard"))
                    rate[batching].append(row["scenes_per_s"])
                ratios.append(float(np.mean(rate[True]) / np.mean(rate[False])))
            gain_rounds[transport] = ratios
            listed = ", ".join(f"x{r:.2f}" for r in ratios)
            print(f"batching gain rounds, {transport}, 32 clients: {listed}", flush=True)
        for transport in ("http", "grpc"):
            for batching in (True, False):
                rates: dict[int, list[float]] = {2: [], 1: []}
                for order in ((2, 1), (1, 2)):
                    for calls in order:
                        server = servers[batching] if calls == 2 else one_call[batching]
                        row = asyncio.run(load(server, transport, 32, args.seconds, "standard"))
                        rates[calls].append(row["scenes_per_s"])
                key = f"{transport}_batching_{'on' if batching else 'off'}"
                concurrency_ab[key] = {f"concurrency_{k}": float(np.mean(v)) for k, v in rates.items()}
                print(f"model concurrency A/B, {key}, 32 clients: {concurrency_ab[key]}", flush=True)
        memory = {"batching": servers[True].peak_rss_mb(), "no_batching": servers[False].peak_rss_mb()}
    finally:
        others = (*list(ab_servers.values())[1:], *one_call.values())
        codes = [s.stop() for s in (*servers.values(), *others)]
    print(f"server peak RSS: {memory}, exit codes {codes}")

    def find(transport: str, batching: bool, clients: int, scene: str = "standard") -> dict:
        key = (scene, transport, batching, clients)
        return next(r for r in rows if (r["scene"], r["transport"], r["batching"], r["clients"]) == key)

    def gain(transport: str, scene: str) -> float:
        return find(transport, True, 32, scene)["scenes_per_s"] / find(transport, False, 32, scene)["scenes_per_s"]

    gains = {t: gain(t, "standard") for t in ("http", "grpc")}
    median_gains = {t: float(np.median(v)) if v else gains[t] for t, v in gain_rounds.items()}
    small_gains = {t: gain(t, "small") for t in ("http", "grpc")}
    load_after = os.getloadavg()
    summary = {
        "machine": machine.line(),
        "model": str(model),
        "load_average_1m_before_after": [round(load_before[0], 2), round(load_after[0], 2)],
        "scene": "10 agents + conditioning agent with 1 plan, 20 samples, horizon 12",
        "seconds_per_config": args.seconds,
        "model_time": reference,
        "rows": rows,
        "server_peak_rss_mb": memory,
        "batching_gain_at_32_clients": gains,
        "batching_gain_at_32_clients_rounds": gain_rounds,
        "batching_gain_at_32_clients_median": median_gains,
        "one_client_p50_ms_by_code": decoder_ab,
        "scenes_per_s_at_32_clients_by_model_concurrency": concurrency_ab,
        "default_server": {k: default_info.get(k) for k in ("decoder", "precision")},
        "batching_gain_at_32_clients_small_scene": small_gains,
        "goals": {
            "single_client_http_p50_ms<=10": find("http", True, 1)["p50_ms"] <= 10.0,
            "peak_rss_mb<400": max(memory.values()) < 400.0,
        },
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "service.json").write_text(json.dumps(summary, indent=1) + "\n")
    lines = [
        "# Service benchmark (`benchmarks/service_bench.py`)",
        "",
        f"Machine: {summary['machine']}. Scene: {summary['scene']}. {args.seconds:g} s per configuration; "
        f"server = `python -m service serve` with one worker ({args.torch_threads or 1} torch thread(s)), "
        "clients = one asyncio process on the same machine.",
        "",
        f"Model: `{model.name}`. 1-minute load average before / after the run: "
        f"{load_before[0]:.2f} / {load_after[0]:.2f} (other work on the machine competes for the 2 cores).",
        "",
        f"In-process model time (validation + featurisation + network): p50 {reference['p50_ms']:.2f} ms, "
        f"p99 {reference['p99_ms']:.2f} ms. One model call over several scenes, ms per scene: "
        + ", ".join(f"{k} scene(s) {v:.2f}" for k, v in per_scene.items())
        + " (the most cross-request batching can save per scene).",
        "",
        "| scene | transport | batching | clients | p50 ms | p99 ms | scenes/s | mean batch | server p50 ms |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['scene']} | {r['transport']} | {'on' if r['batching'] else 'off'} | {r['clients']} | "
            f"{r['p50_ms']:.2f} | {r['p99_ms']:.2f} | {r['scenes_per_s']:.1f} | {r['mean_batch']:.1f} | "
            f"{r['server_p50_ms']:.2f} |"
        )
    lines += [
        "",
        f"Batching gain at 32 clients, standard scene: HTTP x{gains['http']:.2f}, gRPC x{gains['grpc']:.2f}; "
        f"small scene (2 people + robot): HTTP x{small_gains['http']:.2f}, gRPC x{small_gains['grpc']:.2f}.",
        "",
        f"The standard scene's gain again, in {args.gain_rounds} rounds of batching on, off, off, on "
        f"({args.seconds:g} s each, 32 clients; a round's gain is its mean on over its mean off): "
        + "; ".join(
            f"{'HTTP' if t == 'http' else 'gRPC'} "
            + ", ".join(f"x{r:.2f}" for r in v)
            + f" (median x{median_gains[t]:.2f})"
            for t, v in gain_rounds.items()
        )
        + ".",
        "",
        f"Server peak RSS: {', '.join(f'{k} {v:.0f} MB' for k, v in memory.items())}.",
        "",
        "Batching on and off are two live servers; each configuration ran on one, then the other, "
        "the order alternating.",
        "",
        f"The default server runs decoder `{default_info.get('decoder')}`, precision "
        f"`{default_info.get('precision')}` (`decoder=auto`, `NHUMAN_PRECISION=auto`). One client, "
        "standard scene, three live servers timed in turns (A, B, C, C, B, A; the mean of the two p50s): "
        "the default / the native code in float32 / the TorchScript code (float32): "
        + "; ".join(
            f"{t.upper() if t == 'http' else 'gRPC'} {v['default']:.2f} / {v['native_float32']:.2f} / "
            f"{v['torchscript_float32']:.2f} ms"
            for t, v in decoder_ab.items()
        )
        + ".",
        "",
        "`model_concurrency` (model calls at once), standard scene, 32 clients, scenes/s, the default 2 "
        "against 1 (two live servers each, timed in turns A, B, B, A; the mean): "
        + "; ".join(
            f"{k.replace('_batching_', ' batching ').replace('http', 'HTTP').replace('grpc', 'gRPC')}: "
            f"{v['concurrency_2']:.0f} against {v['concurrency_1']:.0f}"
            for k, v in concurrency_ab.items()
        )
        + ".",
        "",
        "p50/p99: latency the client measures; server p50: receipt to answer inside the server (`timing.total_ms`).",
        "",
        "Goals: " + ", ".join(f"{k}: {'met' if v else 'NOT met'}" for k, v in summary["goals"].items()) + ". "
        "Served throughput at 32 clients against the model's own rate in process: serving.md "
        "(`benchmarks/serving_bench.py`).",
        "",
    ]
    (RESULTS / "service.md").write_text("\n".join(lines))
    print("\n".join(lines))
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
