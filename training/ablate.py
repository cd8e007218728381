"""The paper's ablations, rerun: every variant with the same (short) budget and seed.

    python -m training ablate --data DATA/nba/cle_starters_5hz --out training/results --steps 120

Variants (model config changes from the defaults): N_K / K_z / N_GMM as in Table I, the
edge radius 1-5 m (Table II), sum vs mean edge combination, and bi-LSTM / sum / max edge
influence. Each is trained on the NBA training games for the same number of optimiser steps
(a wall-clock cap guards the total) and scored by its best validation NLL (exact, nats
per row, on the same fixed subset of the validation games). Results are written after every variant, so a cut run keeps
what it finished.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch

from model.network import NHumanModel, parameter_count
from training.config import TrainConfig
from training.train import default_model_config, train

# Variant name -> (group, model config changes, the paper's validation NLL or None).
VARIANTS: dict[str, tuple[str, dict[str, Any], float | None]] = {
    "N_K=1 K_z=1 N_GMM=1": ("Table I", {"latent_variables": 1, "latent_values": 1, "mixture_components": 1}, 554.24),
    "N_K=2 K_z=5 N_GMM=1": ("Table I", {"mixture_components": 1}, 263.67),
    "N_K=1 K_z=1 N_GMM=16": ("Table I", {"latent_variables": 1, "latent_values": 1}, -12.30),
    "N_K=2 K_z=5 N_GMM=16 (default)": ("Table I", {}, -19.00),
    "radius 1 m": ("Table II", {"edge_radius": 1.0}, -19.00),
    "radius 2 m": ("Table II", {"edge_radius": 2.0}, -21.94),
    "radius 3 m (default)": ("Table II", {}, -22.17),
    "radius 4 m": ("Table II", {"edge_radius": 4.0}, -23.53),
    "radius 5 m": ("Table II", {"edge_radius": 5.0}, -24.73),
    "edge combine sum (default)": ("edge combination", {}, -23.23),
    "edge combine mean": ("edge combination", {"edge_combine": "mean"}, -21.94),
    "edge influence bi-LSTM (default)": ("edge influence", {}, -21.94),
    "edge influence sum": ("edge influence", {"edge_influence": "sum"}, -15.79),
    "edge influence max": ("edge influence", {"edge_influence": "max"}, -21.04),
}


def _key(changes: dict[str, Any]) -> str:
    return json.dumps(changes, sort_keys=True)


def ablate(
    data_dir: str | Path,
    out_dir: str | Path,
    runs_dir: str | Path,
    *,
    minutes: float,
    steps: int,
    seeds: list[int],
    base: TrainConfig,
    only: list[str] | None = None,
) -> dict[str, Any]:
    """Train every variant (identical changes are trained once) and tabulate."""
    out_dir, runs_dir = Path(out_dir), Path(runs_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    results_path = out_dir / "ablations.json"
    results: dict[str, Any] = json.loads(results_path.read_text()) if results_path.is_file() else {}
    trained: dict[str, dict[str, Any]] = {}
    for name, (group, changes, paper) in VARIANTS.items():
        if only and group not in only and name not in only:
            continue
        key = _key(changes)
        for seed in seeds:
            cache = f"{key}|{seed}"
            if cache not in trained:
                model_cfg = default_model_config(base, **changes)
                cfg = base.replace(seed=seed, max_minutes=minutes, max_steps=steps)
                run = runs_dir / f"{hashlib.sha1(key.encode()).hexdigest()[:10]}_seed{seed}"
                summary = train(cfg, data_dir, run, model_cfg=model_cfg, progress=False)
                torch.manual_seed(0)
                summary["parameters"] = parameter_count(NHumanModel(model_cfg))
                summary["changes"] = changes
                trained[cache] = summary
            entry = results.setdefault(name, {"group": group, "changes": changes, "paper_val_nll": paper, "runs": {}})
            entry["runs"][str(seed)] = trained[cache]
        results_path.write_text(json.dumps(results, indent=1) + "\n")
        (out_dir / "ablations.md").write_text(markdown(results, minutes, base.replace(max_steps=steps)))
    return results


def markdown(results: dict[str, Any], minutes: float, base: TrainConfig) -> str:
    lines = [
        "# Ablations (NBA validation games)\n\n",
        f"Every variant: same seed(s), the same {base.max_steps} optimiser steps of about {base.batch_rows} rows "
        f"(with a {minutes:g}-minute cap per variant: see 'stopped by') on the 5 NBA training games ",
        f"(every {base.frame_stride}th frame), 1 CPU thread, everything else at the defaults; score = best exact ",
        f"validation NLL (nats per row, {base.max_val_rows} fixed validation rows) of the future positions at 5 Hz. ",
        "The paper's numbers are on its own 25 Hz data with its own budget, so only the ORDER within a group is ",
        "comparable, not the values. Rerun: `python -m training ablate` (see training/ablate.py).\n\n",
        "| group | variant | ours: val NLL (mean over seeds) | epochs | stopped by | wall (s) | parameters "
        "| paper: val NLL |\n",
        "|---|---|---|---|---|---|---|---|\n",
    ]
    for name, entry in results.items():
        runs = list(entry["runs"].values())
        nll = sum(r["best_val_nll"] for r in runs) / len(runs)
        epochs = "/".join(str(r["epochs"]) for r in runs)
        paper = "–" if entry["paper_val_nll"] is None else f"{entry['paper_val_nll']:.2f}"
        params = runs[0].get("parameters", "")
        stop = "/".join(str(r.get("stop_reason", "")) for r in runs)
        wall = "/".join(f"{r.get('wall_s', 0):.0f}" for r in runs)
        lines.append(f"| {entry['group']} | {name} | {nll:.2f} | {epochs} | {stop} | {wall} | {params} | {paper} |\n")
    return "".join(lines)
