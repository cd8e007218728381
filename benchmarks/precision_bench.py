"""float32 vs bfloat16 decoder matmuls: accuracy on held-out data and model time.

    python benchmarks/precision_bench.py --data DATA/eth_ucy [--split eth] [--seeds 5]

Loads the shipped ``pedestrians.pt`` (trained on the four other ETH/UCY scenes) twice,
once per precision, and runs the split's held-out test scene through
`ScenePredictor.predict` with the same seeds: best-of-20 and most-likely ADE/FDE per
seed, and the mean and spread over seeds. Then the time of the standard scene
(10 agents + conditioning agent, 20 samples, horizon 12) at 1 and 2 threads. bfloat16
is an inference option (``NHUMAN_PRECISION``, float32 by default); this is what it costs.
Writes benchmarks/results/precision.{json,md}. ``DATA`` is the folder of the ETH/UCY
files (see training/README.md); nothing here reads it except this script.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from model.export import load  # noqa: E402
from model.inference import PRECISIONS, Request, native_bfloat16  # noqa: E402
from model.synthetic import crowd  # noqa: E402
from training import data as D  # noqa: E402
from training.evaluate import displacement_metrics, evaluation_snapshots  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
ARTIFACT = ROOT / "model" / "artifacts" / "pedestrians.pt"


def accuracy(predictor, snaps, seed: int) -> dict[str, float]:
    return displacement_metrics(predictor, snaps, samples=20, seed=seed * 100_003)


def standard_time(predictor, threads: int, runs: int) -> dict[str, float]:
    torch.set_num_threads(threads)
    req = [Request(crowd(10, seed=0), num_samples=20, seed=0)]
    for _ in range(20):
        predictor.predict(req)
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        predictor.predict(req)
        times.append(time.perf_counter() - t)
    ms = np.array(times) * 1e3
    return {"p50_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="the ETH/UCY folder (holding eth/, hotel/, ...)")
    parser.add_argument("--split", default="eth", help="the split the shipped model was NOT trained on")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--runs", type=int, default=300, help="timed runs per precision and thread count")
    args = parser.parse_args()
    predictors = {p: load(ARTIFACT, precision=p) for p in PRECISIONS}
    config = predictors["float32"].config
    snaps = evaluation_snapshots(D.load_eth_ucy(args.data, args.split, "test"), config)
    load_before = os.getloadavg()[0]
    out: dict = {"split": args.split, "seeds": args.seeds, "accuracy": {}, "time": {}}
    for name, predictor in predictors.items():
        torch.set_num_threads(1)
        runs = [accuracy(predictor, snaps, seed) for seed in range(args.seeds)]
        keys = [k for k in runs[0] if k != "count"]
        out["accuracy"][name] = {
            "per_seed": runs,
            "mean": {k: float(np.mean([r[k] for r in runs])) for k in keys},
            "std": {k: float(np.std([r[k] for r in runs])) for k in keys},
            "count": runs[0]["count"],
        }
    for threads in (1, 2):
        for name, predictor in predictors.items():
            out["time"][f"{name}_{threads}"] = standard_time(predictor, threads, args.runs)
    out["machine"] = {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "bf16_native": native_bfloat16(),
        "load_average_before_after": [load_before, os.getloadavg()[0]],
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "precision.json").write_text(json.dumps(out, indent=1) + "\n")
    lines = [
        "# Decoder precision: float32 vs bfloat16 (`benchmarks/precision_bench.py`)",
        "",
        f"Model `pedestrians.pt`, held-out ETH/UCY scene `{args.split}` ({out['accuracy']['float32']['count']} "
        f"agents), {args.seeds} seeds (mean ± std over seeds). CPU has native bf16: {out['machine']['bf16_native']}. "
        f"1-minute load average before / after: {load_before:.2f} / {os.getloadavg()[0]:.2f}.",
        "",
        "| precision | best-of-20 ADE | best-of-20 FDE | most-likely ADE | most-likely FDE |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, acc in out["accuracy"].items():
        cells = [f"{acc['mean'][k]:.4f} ± {acc['std'][k]:.4f}" for k in keys]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Most-likely futures are deterministic, so their spread over seeds is 0. The service's default stays "
        "float32: bfloat16 rounding magnifies the last-bit float32 differences between batch sizes, so under "
        "bfloat16 a scene's samples move by ~mm with the scenes it is batched with "
        "(`tests/test_service_load.py`), where float32 keeps them within 1e-4 m.",
        "",
        "Standard scene (10 agents + conditioning agent, 20 samples, horizon 12), `ScenePredictor.predict`:",
        "",
        "| precision | threads | p50 ms | p90 ms |",
        "|---|---:|---:|---:|",
    ]
    for key, t in out["time"].items():
        name, threads = key.rsplit("_", 1)
        lines.append(f"| {name} | {threads} | {t['p50_ms']:.2f} | {t['p90_ms']:.2f} |")
    (RESULTS / "precision.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
