"""Each decoder backend's time as a multiple of this CPU's own floor: prints a table, writes results.

    python benchmarks/floor_bench.py [--calls 200] [--quick]

The floor of a scene is the FLOPs of the matrix products its sampling decoder must do (per
step and sample: the LSTM's recurrent product [4H x (H+2)] and the mixture head's
[6M x H]) divided by the rate at which this CPU multiplies float32 matrices of exactly
those shapes, measured in the same run on one thread and on two threads each taking half
of the samples (the service's default: one torch thread, the decoder's samples in two
threads), whichever is faster (a shared VM's second core is at times worth less than
nothing). Scenes: the standard one (10 people + a robot with one plan, 20 samples, horizon
12) and 75 people (20 samples). Each backend is timed through `ScenePredictor.predict` (the
whole call: graph, noise, encoders, decoder, unpacking) on the shipped default model, in
blocks that take turns; the AOTInductor decoder from a .pt2 compiled from it in the run,
timed the same way in a process of its own (with its own floor). Goals (float32, the C++
decoder): the standard scene within 1.5x of its floor, 75 agents within 2x.

Writes benchmarks/results/<cpu family>/floor.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import machine  # noqa: E402  (benchmarks/, the script's folder)

from model import native  # noqa: E402
from model.compiled import compile_artifact  # noqa: E402
from model.export import load  # noqa: E402
from model.inference import MAX_PART_ROWS, Request, ScenePredictor, cpu_has_bfloat16  # noqa: E402
from model.synthetic import crowd  # noqa: E402
from service.settings import default_model_path  # noqa: E402

RESULTS = machine.results_dir()
SCENES = {"standard (10 + robot)": 10, "75 agents + robot": 75}
GOALS = {"standard (10 + robot)": 1.5, "75 agents + robot": 2.0}
SAMPLES = 20
FLOOR, FLOOR_ONE = "products alone, 2 threads", "products alone, 1 thread"


def decoder_flops(rows: int, hidden: int, components: int, steps: int) -> int:
    """Multiply-adds x 2 of the recurrent and the head product over the whole horizon."""
    return 2 * rows * steps * (4 * hidden * (hidden + 2) + 6 * components * hidden)


def products(rows: int, hidden: int, components: int, steps: int, threads: int, pool: ThreadPoolExecutor):
    """A call that does only the decoder's products for ``rows`` samples over ``steps`` steps,
    the samples split over ``threads`` threads (torch releases the GIL in a matmul), each on
    one intra-op thread and in parts of at most MAX_PART_ROWS columns, as the decoder does."""
    share = -(-rows // threads)
    widths = [min(MAX_PART_ROWS, share - a) for a in range(0, share, MAX_PART_ROWS)]
    w_rec, w_head = torch.randn(4 * hidden, hidden + 2), torch.randn(6 * components, hidden)

    def buffers() -> list[tuple[torch.Tensor, ...]]:
        return [
            (
                torch.randn(hidden + 2, w),
                torch.randn(hidden, w),
                torch.empty(4 * hidden, w),
                torch.empty(6 * components, w),
            )
            for w in widths
        ]

    per_thread = [buffers() for _ in range(threads)]

    def work(parts: list[tuple[torch.Tensor, ...]]) -> None:
        torch.set_num_threads(1)  # per thread: a new thread would start OpenMP's team on every core
        for _ in range(steps):
            for a, h, out_rec, out_head in parts:
                torch.mm(w_rec, a, out=out_rec)
                torch.mm(w_head, h, out=out_head)

    def call() -> None:
        helpers = [pool.submit(work, parts) for parts in per_thread[1:]]
        work(per_thread[0])
        for f in helpers:
            f.result()

    return call


def backends(artifact: Path, pt2: Path | None) -> dict[str, ScenePredictor]:
    """The decoders this CPU can run, each with the service's 2 decoder threads; with a
    .pt2 (of the same model), only its AOTInductor decoder, also on 1 thread, as its calls
    hold the GIL."""
    if pt2 is not None:
        kinds = [
            ("AOTInductor decoder, float32", pt2, "compiled", "float32", 2),
            ("AOTInductor decoder, float32, 1 decoder thread", pt2, "compiled", "float32", 1),
        ]
    else:
        kinds = [("TorchScript decoder, float32", artifact, "torchscript", "float32", 2)]
        if native.available():
            kinds.insert(0, ("C++ decoder, float32", artifact, "native", "float32", 2))
            if cpu_has_bfloat16() and native.bfloat16_available():
                kinds.insert(1, ("C++ decoder, bfloat16", artifact, "native", "bfloat16", 2))
    out = {}
    for name, path, decoder, precision, threads in kinds:
        out[name] = load(path, decoder=decoder, precision=precision)
        out[name].set_decoder_threads(threads)
    return out


def time_blocks(calls_of: dict[str, Callable[[], object]], calls: int, rounds: int = 6) -> dict[str, dict]:
    """p50 and p90 ms of each call, in blocks of back-to-back calls that take turns (this VM's
    speed drifts within minutes: the floor and the backends see the same drift)."""
    times: dict[str, list[float]] = {name: [] for name in calls_of}
    for r in range(rounds):
        for name, fn in calls_of.items() if r % 2 == 0 else reversed(calls_of.items()):
            for i in range(3 + max(1, calls // rounds)):
                t = time.perf_counter()
                fn()
                if i >= 3:
                    times[name].append(time.perf_counter() - t)
    ms = {n: np.array(v) * 1e3 for n, v in times.items()}
    return {n: {"p50_ms": float(np.median(v)), "p90_ms": float(np.percentile(v, 90))} for n, v in ms.items()}


def measure(predictors: dict[str, ScenePredictor], calls: int) -> list[dict]:
    """Per scene: the floor, and each predictor's p50 and p90 against it."""
    config = next(iter(predictors.values())).config
    hidden, components, steps = config.decoder_hidden, config.mixture_components, config.horizon
    scenes = []
    pool = ThreadPoolExecutor(1)
    for label, agents in SCENES.items():
        rows = agents * SAMPLES
        flops = decoder_flops(rows, hidden, components, steps)
        req = Request(crowd(agents, seed=0), num_samples=SAMPLES, seed=0)
        calls_of: dict[str, Callable[[], object]] = {
            FLOOR_ONE: products(rows, hidden, components, steps, 1, pool),
            FLOOR: products(rows, hidden, components, steps, 2, pool),
        }
        calls_of.update({name: (lambda p=p, r=req: p.predict([r])) for name, p in predictors.items()})
        timed = time_blocks(calls_of, calls)
        one, two = timed.pop(FLOOR_ONE), timed.pop(FLOOR)
        floor = min(one["p50_ms"], two["p50_ms"])
        for t in timed.values():
            t["floor_ms"] = floor
            t["x_floor"] = t["p50_ms"] / floor
        scenes.append(
            {
                "scene": label,
                "agents": agents,
                "decoder_samples": rows,
                "decoder_mflop": flops / 1e6,
                "gflops_one_thread": flops / one["p50_ms"] / 1e6,
                "gflops_two_threads": flops / two["p50_ms"] / 1e6,
                "floor_ms_one_thread": one["p50_ms"],
                "floor_ms_two_threads": two["p50_ms"],
                "floor_ms": floor,
                "goal_x_floor": GOALS[label],
                "backends": timed,
            }
        )
    return scenes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=200, help="timed calls per backend and scene")
    parser.add_argument("--model", type=Path, default=None, help="artifact (default: the shipped one)")
    parser.add_argument("--quick", action="store_true", help="a few calls, nothing written (a smoke test)")
    parser.add_argument("--no-compiled", action="store_true", help="skip the AOTInductor decoder (its compile)")
    parser.add_argument("--compiled-only", nargs=2, type=Path, metavar=("PT2", "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    artifact = args.model or default_model_path()
    calls = 12 if args.quick else args.calls
    if args.compiled_only:  # the child process below
        pt2, out = args.compiled_only
        out.write_text(json.dumps(measure(backends(artifact, pt2), calls)))
        return
    info = machine.describe()
    print(machine.line(info))
    scenes = measure(backends(artifact, None), calls)
    if not args.no_compiled:
        # The AOTInductor code runs in a process of its own, against its own floor: in the
        # same process the other backends ran slower once it had run (cause not pinned down).
        with tempfile.TemporaryDirectory() as tmp:
            pt2, out = Path(tmp) / "model.pt2", Path(tmp) / "compiled.json"
            compile_artifact(artifact, pt2)
            command = [sys.executable, __file__, "--calls", str(calls), "--compiled-only", str(pt2), str(out)]
            if args.model:
                command += ["--model", str(args.model)]
            subprocess.run(command, check=True)
            for scene, compiled in zip(scenes, json.loads(out.read_text()), strict=True):
                scene["backends"].update(compiled["backends"])
    for sc in scenes:
        for name, t in sc["backends"].items():
            print(
                f"{sc['scene']:>22} {name:>30}: p50 {t['p50_ms']:7.2f} ms = {t['x_floor']:.2f} x floor "
                f"({t['floor_ms']:.2f} ms)"
            )
    default = "C++ decoder, float32" if native.available() else "TorchScript decoder, float32"
    summary = {"machine": info, "calls": calls, "model": artifact.name, "default": default, "scenes": scenes}
    if not args.quick:
        (RESULTS / "floor.json").write_text(json.dumps(summary, indent=1) + "\n")
        write_markdown(summary)


def write_markdown(s: dict) -> None:
    lines = [
        "# Time against this CPU's floor (`benchmarks/floor_bench.py`)",
        "",
        f"{machine.line(s['machine'])}. Model `{s['model']}`; 1 torch thread, the decoder's samples in 2 threads "
        "(the service's default). Floor = the FLOPs of the decoder's matrix products (recurrent and "
        "mixture-head product, every step and sample) divided by this CPU's float32 rate at those "
        "shapes on one thread or on two, whichever is faster, measured in the same run. p50 of the whole "
        f"`ScenePredictor.predict` call, {s['calls']} calls per backend and scene in blocks that take turns; "
        "the AOTInductor decoder in a process of its own, against the floor measured there.",
        "",
        "| scene | decoder MFLOP | GFLOP/s, 1 thread | GFLOP/s, 2 threads | floor ms | backend | p50 ms | "
        "p90 ms | x floor | goal |",
        "|---|---:|---:|---:|---:|---|---:|---:|---:|---|",
    ]
    for sc in s["scenes"]:
        for name, t in sc["backends"].items():
            met = "met" if t["x_floor"] <= sc["goal_x_floor"] else "missed"
            goal = f"<= {sc['goal_x_floor']:g}x: {met}" if name == s["default"] else "-"
            lines.append(
                f"| {sc['scene']} | {sc['decoder_mflop']:.0f} | {sc['gflops_one_thread']:.0f} | "
                f"{sc['gflops_two_threads']:.0f} | {t['floor_ms']:.2f} | {name} | {t['p50_ms']:.2f} | "
                f"{t['p90_ms']:.2f} | {t['x_floor']:.2f} | {goal} |"
            )
    lines.append("")
    (RESULTS / "floor.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
