"""Model calls at once against decoder threads per call, in one process, no transport.

The service runs up to two model calls at once (`model_concurrency=2`), and a call
may split its decoder samples between two threads (`decoder_threads=2`). This
measures, for calls of 13 standard scenes (what 32 clients batch into) and of 1 scene
(no batching), throughput and CPU time per scene for:

- 1 call at a time on 1 decoder thread (the reference: no sharing at all);
- 1 call at a time on 2 decoder threads (a lone call's split: what `decoder_share` gives it);
- 2 calls at once on 1 decoder thread each (what `decoder_share` gives them);
- 2 calls at once on 2 decoder threads each (4 decoder threads on the cores).

Each configuration runs for ``--seconds`` in every one of ``--rounds`` rounds, the order
reversed every other round (this VM's speed drifts by tens of per cent within minutes); the
tables give the median and the range over the rounds. CPU time is the process's
(getrusage), every thread included.

    .venv/bin/python benchmarks/concurrency_bench.py [--seconds 1.5] [--rounds 8]

Writes benchmarks/results/<cpu family>/concurrency.md and benchmarks/results/concurrency.json.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import threading
import time
from pathlib import Path

import orjson

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import machine  # noqa: E402  (benchmarks/, the script's folder)
from service_bench import standard_scene  # noqa: E402  (benchmarks/, the script's folder)

from service.http_app import to_query  # noqa: E402
from service.predictor import Predictor  # noqa: E402
from service.settings import Settings, default_model_path  # noqa: E402

RESULTS = machine.results_dir()
CONFIGS = ((1, 1), (1, 2), (2, 1), (2, 2))  # (model calls at once, decoder threads per call)
DECODERS = ("native", "torchscript")
SIZES = (13, 1)  # standard scenes per call


def _cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def measure(predictor: Predictor, requests: list, calls: int, threads: int, seconds: float) -> tuple[float, float]:
    """(scenes per second, ms of CPU per scene) with ``calls`` threads calling the model back to back."""
    model = predictor.model
    done = [0] * calls
    until = time.perf_counter() + seconds

    def work(k: int) -> None:
        while time.perf_counter() < until:
            model.predict(requests, validated=True, decoder_threads=threads)
            done[k] += len(requests)

    workers = [threading.Thread(target=work, args=(k,)) for k in range(calls)]
    cpu, wall = _cpu(), time.perf_counter()
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    wall, cpu = time.perf_counter() - wall, _cpu() - cpu
    scenes = sum(done)
    return scenes / wall, 1000 * cpu / scenes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.5, help="seconds per configuration and round")
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--model", type=Path, default=None, help="artifact (default: the shipped one)")
    args = parser.parse_args()
    settings = Settings(model=args.model or default_model_path(), decoder_threads=2)
    predictor = Predictor(settings)
    predictor.load()
    if not predictor.ready:
        raise SystemExit(f"model did not load: {predictor.error}")
    load_before = os.getloadavg()
    scenes = [predictor.prepare(to_query(orjson.dumps(standard_scene(seed=s)))) for s in range(max(SIZES))]
    results: dict[str, list[dict]] = {}
    decoders = [d for d in DECODERS if d == "torchscript" or predictor.model.decoder == "native"]
    configs = [(d, c, t) for d in decoders for c, t in CONFIGS]
    for size in SIZES:
        requests = [job.request for job in scenes[:size]]
        for decoder in decoders:
            predictor.model.set_decoder(decoder)
            for _ in range(2):
                predictor.model.predict(requests, validated=True)  # warm
        runs: dict[tuple[str, int, int], list[tuple[float, float]]] = {c: [] for c in configs}
        for r in range(args.rounds):
            for decoder, calls, threads in configs if r % 2 == 0 else configs[::-1]:
                predictor.model.set_decoder(decoder)
                runs[(decoder, calls, threads)].append(measure(predictor, requests, calls, threads, args.seconds))
        rows = []
        for (decoder, calls, threads), values in runs.items():
            rate, cpu = [v[0] for v in values], [v[1] for v in values]
            row = {
                "decoder": decoder,
                "calls": calls,
                "decoder_threads": threads,
                "scenes_per_s": statistics.median(rate),
                "scenes_per_s_range": [min(rate), max(rate)],
                "cpu_ms_per_scene": statistics.median(cpu),
                "cpu_ms_per_scene_range": [min(cpu), max(cpu)],
            }
            rows.append(row)
            print(
                f"{decoder}, {size:2d} scene(s) per call, {calls} call(s) at once x {threads} decoder thread(s): "
                f"{row['scenes_per_s']:.0f} scenes/s, {row['cpu_ms_per_scene']:.2f} ms CPU a scene",
                flush=True,
            )
        results[str(size)] = rows
    load_after = os.getloadavg()
    write(results, args, load_before, load_after)


def verdicts(results: dict[str, list[dict]]) -> list[dict]:
    """The gain of each thread-sharing mechanism, A against B in the same run."""

    def rate(size: str, decoder: str, calls: int, threads: int) -> float | None:
        for r in results[size]:
            if (r["decoder"], r["calls"], r["decoder_threads"]) == (decoder, calls, threads):
                return r["scenes_per_s"]
        return None

    out = []
    for size in results:
        for what, decoder, a, b in (
            ("C++ decoder's thread pool: a lone call on 2 threads against 1", "native", (1, 2), (1, 1)),
            ("TorchScript decoder's Python pool: a lone call on 2 threads against 1", "torchscript", (1, 2), (1, 1)),
            ("decoder share: 2 calls at once on 1 decoder thread each against 2 each", "native", (2, 1), (2, 2)),
        ):
            with_it, without = rate(size, decoder, *a), rate(size, decoder, *b)
            if with_it and without:
                out.append({"scenes_per_call": int(size), "mechanism": what, "gain": with_it / without})
    return out


def best_gain(gains: list[dict]) -> dict[str, float]:
    out: dict[str, float] = {}
    for g in gains:
        out[g["mechanism"]] = max(out.get(g["mechanism"], 0.0), g["gain"])
    return out


def write(results: dict[str, list[dict]], args: argparse.Namespace, load_before, load_after) -> None:
    meta = {
        "machine": machine.line(),
        "seconds": args.seconds,
        "rounds": args.rounds,
        "load_average_before_after": [load_before[0], load_after[0]],
    }
    gains = verdicts(results)
    (RESULTS / "concurrency.json").write_text(
        json.dumps({"meta": meta, "results": results, "gains": gains}, indent=2) + "\n"
    )
    lines = [
        "# Model calls at once against decoder threads per call (`benchmarks/concurrency_bench.py`)",
        "",
        f"Machine: {meta['machine']}. In one process, no transport: threads calling the model back to back "
        f"on calls of standard scenes (10 people + robot, 20 samples, horizon 12), 1 torch thread. "
        f"{args.rounds} rounds of {args.seconds} s per configuration, the order reversed every other round; "
        "median [range] over the rounds. CPU: the whole process's. 1-minute load average before / after: "
        f"{load_before[0]:.2f} / {load_after[0]:.2f}.",
        "",
        "## Gain of each mechanism (throughput with it / without it)",
        "",
        "| mechanism | scenes per call | gain |",
        "|---|---:|---:|",
        *(f"| {g['mechanism']} | {g['scenes_per_call']} | x{g['gain']:.2f} |" for g in gains),
        "",
        "The service keeps a mechanism that gains 5% or more in one of these workloads: "
        + "; ".join(
            f"{m.split(':')[0]}: {'kept' if best >= 1.05 else 'dropped'}" for m, best in best_gain(gains).items()
        )
        + ".",
        "",
        "## Every configuration",
        "",
        "| decoder | scenes per call | calls at once | decoder threads per call | scenes/s | CPU ms per scene |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for size, rows in results.items():
        for row in rows:
            low, high = row["scenes_per_s_range"]
            c_low, c_high = row["cpu_ms_per_scene_range"]
            lines.append(
                f"| {row['decoder']} | {size} | {row['calls']} | {row['decoder_threads']} | "
                f"{row['scenes_per_s']:.0f} [{low:.0f}-{high:.0f}] | "
                f"{row['cpu_ms_per_scene']:.2f} [{c_low:.2f}-{c_high:.2f}] |"
            )
    lines.append("")
    (RESULTS / "concurrency.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
