"""The paper's ablations, rerun: every variant with the same budget and seeds.

    python -m training ablate --data DATA/nba/cle_starters_5hz --out training/results --steps 0 --seeds 0,1,2

Variants (model config changes from the defaults): N_K / K_z / N_GMM as in Table I, the
edge radius 1-5 m (Table II), sum vs mean edge combination, and bi-LSTM / sum / max edge
influence. Each is trained on the NBA training games for the same number of optimiser steps,
or with ``--steps 0`` until its validation NLL stops improving (a wall-clock cap guards the
total), and scored by its best validation NLL (exact, nats
per row, on the same fixed subset of the validation games). Results are written after every variant, so a cut run keeps
what it finished, and two invocations with different ``--only`` (one per core) share one results file.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
from pathlib import Path
from typing import Any

import numpy as np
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


def _train_variant(
    data_dir: str, runs_dir: str, key: str, seed: int, base: TrainConfig, minutes: float, steps: int
) -> tuple[str, int, dict[str, Any]]:
    torch.set_num_threads(1)
    changes = json.loads(key)
    model_cfg = default_model_config(base, **changes)
    cfg = base.replace(seed=seed, max_minutes=minutes, max_steps=steps)
    run = Path(runs_dir) / f"{hashlib.sha1(key.encode()).hexdigest()[:10]}_seed{seed}"
    summary = train(cfg, data_dir, run, model_cfg=model_cfg, progress=False)
    torch.manual_seed(0)
    summary["parameters"] = parameter_count(NHumanModel(model_cfg))
    summary["changes"] = changes
    summary["budget"] = {"max_steps": steps, "max_minutes": minutes, "patience": base.patience}
    summary["budget"]["batch_rows"] = base.batch_rows
    return key, seed, summary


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
    workers: int = 1,
) -> dict[str, Any]:
    """Train every variant and seed (identical changes are trained once; ``workers`` at a time,
    one thread each) and tabulate; the tables are rewritten after every finished run."""
    out_dir, runs_dir = Path(out_dir), Path(runs_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    results_path = out_dir / "ablations.json"
    results: dict[str, Any] = json.loads(results_path.read_text()) if results_path.is_file() else {}
    pending_records: list[tuple[str, int, dict[str, Any]]] = []
    chosen = {n: v for n, v in VARIANTS.items() if not only or v[0] in only or n in only}
    budget = {"max_steps": steps, "max_minutes": minutes, "patience": base.patience, "batch_rows": base.batch_rows}

    def done_before(key: str, seed: int) -> dict[str, Any] | None:
        """A run of this variant and seed under the same budget, from an earlier (cut) invocation."""
        for entry in results.values():
            run = entry["runs"].get(str(seed))
            if _key(entry["changes"]) == key and run and run.get("budget") == budget:
                return run
        return None

    tasks = sorted({(_key(changes), seed) for _, changes, _ in chosen.values() for seed in seeds})
    for key, seed in [t for t in tasks if done_before(*t)]:
        record_only = done_before(key, seed)
        tasks.remove((key, seed))
        pending_records.append((key, seed, record_only))
    args = [(str(data_dir), str(runs_dir), key, seed, base, minutes, steps) for key, seed in tasks]

    def record(key: str, seed: int, summary: dict[str, Any]) -> None:
        # Re-read first: another invocation (other variants, the other core) may have written since.
        if results_path.is_file():
            for name, entry in json.loads(results_path.read_text()).items():
                mine = results.setdefault(name, entry)
                for other_seed, run in entry["runs"].items():
                    mine["runs"].setdefault(other_seed, run)
        for name, (group, changes, paper) in chosen.items():
            if _key(changes) == key:
                entry = results.setdefault(
                    name, {"group": group, "changes": changes, "paper_val_nll": paper, "runs": {}}
                )
                entry["runs"][str(seed)] = summary
        # One budget per table: runs under another budget (an earlier invocation's) are dropped.
        for name in list(results):
            results[name]["runs"] = {k: r for k, r in results[name]["runs"].items() if r.get("budget") == budget}
            if not results[name]["runs"]:
                del results[name]
        results_path.write_text(json.dumps(results, indent=1) + "\n")
        (out_dir / "ablations.md").write_text(markdown(results, minutes, base.replace(max_steps=steps)))

    for done in pending_records:  # variants that share changes with a finished one
        record(*done)
    if workers > 1 and len(args) > 1:
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            for done in pool.imap_unordered(_train_star, args):
                record(*done)
    else:
        for a in args:
            record(*_train_variant(*a))
    return results


def _train_star(args: tuple) -> tuple[str, int, dict[str, Any]]:
    return _train_variant(*args)


def _order_verdict(
    ours: float, ours_default: float, spread: float, paper: float | None, paper_default: float | None
) -> str:
    """Does this row sit on the same side of its group's default as in the paper (lower NLL is better)?"""
    if paper is None or paper_default is None or paper == paper_default:
        return "–"
    diff = ours - ours_default
    if abs(diff) <= spread:
        return "within noise"
    return "holds" if (diff > 0) == (paper > paper_default) else "reversed"


def markdown(results: dict[str, Any], minutes: float, base: TrainConfig) -> str:
    budget = (
        f"the same {base.max_steps} optimiser steps"
        if base.max_steps > 0
        else f"training until the validation NLL stops improving ({base.patience} epochs of patience)"
    )
    lines = [
        "# Ablations (NBA validation games)\n\n",
        f"Every variant: {budget} of about {base.batch_rows} rows, with a {minutes:g}-minute cap per run (see "
        f"'stopped by'), on the 5 NBA training games (every {base.frame_stride}th frame), 1 CPU thread, everything "
        f"else at the defaults; score = best exact validation NLL (nats per row, {base.max_val_rows} fixed validation "
        "rows) of the future positions at 5 Hz, mean +- standard deviation over the seeds. The paper's numbers are on "
        "its own 25 Hz data with its own budget, so only the ORDER within a group is comparable: 'order' says whether "
        "the row sits on the same side of its group's default as in the paper, or within one standard deviation of "
        "it. Rerun: `python -m training ablate` (see training/ablate.py).\n\n",
        "| group | variant | ours: val NLL | seeds | epochs | stopped by | wall (s) | parameters | paper: val NLL "
        "| order |\n",
        "|---|---|---|---|---|---|---|---|---|---|\n",
    ]
    stats = {}
    for name, entry in results.items():
        values = np.array([r["best_val_nll"] for r in entry["runs"].values()])
        stats[name] = (float(values.mean()), float(values.std(ddof=1)) if len(values) > 1 else 0.0)
    defaults = {e["group"]: n for n, e in results.items() if "(default)" in n}
    order = list(VARIANTS)
    for name, entry in sorted(results.items(), key=lambda kv: order.index(kv[0]) if kv[0] in order else len(order)):
        runs = list(entry["runs"].values())
        mean, std = stats[name]
        default = defaults.get(entry["group"])
        verdict = "–"
        if default and default != name:
            spread = max(std, stats[default][1])
            verdict = _order_verdict(
                mean, stats[default][0], spread, entry["paper_val_nll"], results[default]["paper_val_nll"]
            )
        epochs = "/".join(str(r["epochs"]) for r in runs)
        spread_text = f" +- {std:.2f}" if len(runs) > 1 else ""
        paper = "–" if entry["paper_val_nll"] is None else f"{entry['paper_val_nll']:.2f}"
        params = runs[0].get("parameters", "")
        stop = "/".join(sorted({str(r.get("stop_reason", "")) for r in runs}))
        wall = "/".join(f"{r.get('wall_s', 0):.0f}" for r in runs)
        lines.append(
            f"| {entry['group']} | {name} | {mean:.2f}{spread_text} | {len(runs)} | {epochs} | {stop} | {wall} | "
            f"{params} | {paper} | {verdict} |\n"
        )
    return "".join(lines)
