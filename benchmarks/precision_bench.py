"""float32 vs bfloat16 decoder matmuls: accuracy on held-out data and model time.

    python benchmarks/precision_bench.py --data DATA/eth_ucy [--split eth] [--seeds 5]

Loads the shipped ``pedestrians.pt`` (trained on the four other ETH/UCY scenes) twice,
once per precision, and runs the split's held-out test scene through
`ScenePredictor.predict` with the same seeds: best-of-20 and most-likely ADE/FDE per
seed, and the mean and spread over seeds. Then the time of the standard scene
(10 agents + conditioning agent, 20 samples, horizon 12) on one core, on torch's 2
threads, and with the service's default of 1 torch thread and the decoder split between
2 threads. bfloat16 is an inference option (``NHUMAN_PRECISION``, float32 by default);
this is what it costs. Both load with ``decoder=auto``, as the service does: the C++ loop
(bfloat16 in its own AVX-512 BF16 kernel) where it builds and the CPU runs it.
Writes benchmarks/results/<cpu family>/precision.{json,md}. ``DATA`` is the folder of the ETH/UCY
files (see training/README.md); nothing here reads it except this script.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import machine  # noqa: E402  (benchmarks/, the script's folder)

from model.export import load  # noqa: E402
from model.inference import PRECISIONS, Request, cpu_has_bfloat16, native_bfloat16  # noqa: E402
from model.synthetic import crowd  # noqa: E402
from training import data as D  # noqa: E402
from training.evaluate import displacement_metrics, evaluation_snapshots  # noqa: E402

RESULTS = machine.results_dir()
ARTIFACT = ROOT / "model" / "artifacts" / "pedestrians.pt"


def accuracy(predictor, snaps, seed: int) -> dict[str, float]:
    return displacement_metrics(predictor, snaps, samples=20, seed=seed * 100_003)


def standard_times(predictors: dict, settings: dict, runs: int, rounds: int = 5) -> dict[str, dict[str, float]]:
    """The standard scene for every precision and thread setting, in blocks that take turns
    over ``rounds`` rounds, so that this VM's drifting speed weighs on all alike."""
    req = [Request(crowd(10, seed=0), num_samples=20, seed=0)]
    times: dict[str, list[float]] = {f"{n}|{s}": [] for s in settings for n in predictors}
    for _ in range(rounds):
        for setting, (threads, decoder_threads) in settings.items():
            for name, predictor in predictors.items():
                torch.set_num_threads(threads)
                predictor.set_decoder_threads(decoder_threads)
                for i in range(5 + runs // rounds):
                    t = time.perf_counter()
                    predictor.predict(req)
                    if i >= 5:
                        times[f"{name}|{setting}"].append(time.perf_counter() - t)
                if threads > 1:
                    time.sleep(0.5)  # OpenMP's threads spin for a while after a 2-thread block
    torch.set_num_threads(1)
    out = {}
    for key, values in times.items():
        ms = np.array(values) * 1e3
        out[key] = {"p50_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90))}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="the ETH/UCY folder (holding eth/, hotel/, ...)")
    parser.add_argument("--split", default="eth", help="the split the shipped model was NOT trained on")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--runs", type=int, default=300, help="timed runs per precision and thread count")
    args = parser.parse_args()
    if not cpu_has_bfloat16():
        raise SystemExit("precision_bench: this CPU has no bfloat16 arithmetic, so the service refuses bfloat16 here")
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
    settings = {"one core": (1, 1), "2 torch threads": (2, 1), "1 torch thread, decoder in 2 threads": (1, 2)}
    out["time"] = standard_times(predictors, settings, args.runs)
    out["decoder"] = {name: p.decoder for name, p in predictors.items()}
    out["machine"] = {
        **machine.describe(),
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
        "| precision | decoder loop | best-of-20 ADE | best-of-20 FDE | most-likely ADE | most-likely FDE |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for name, acc in out["accuracy"].items():
        cells = [f"{acc['mean'][k]:.4f} ± {acc['std'][k]:.4f}" for k in keys]
        lines.append(f"| {name} | {out['decoder'][name]} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Most-likely futures are deterministic, so their spread over seeds is 0. With the native code (C++ "
        "encoders and decoder loop) a scene's answer does not depend on the scenes it is batched with, bit for "
        "bit, in either precision (`tests/test_service_load.py`); with the TorchScript loop, bfloat16 rounding "
        "magnifies the last-bit float32 differences between batch sizes to ~mm.",
        "",
        "Standard scene (10 agents + conditioning agent, 20 samples, horizon 12), `ScenePredictor.predict`, "
        "the settings and precisions timed in turns over 5 rounds:",
        "",
        "| precision | threads | p50 ms | p90 ms |",
        "|---|---|---:|---:|",
    ]
    for key, t in out["time"].items():
        name, setting = key.split("|")
        lines.append(f"| {name} | {setting} | {t['p50_ms']:.2f} | {t['p90_ms']:.2f} |")
    (RESULTS / "precision.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
