"""Which training scheme makes the latent carry the modes? Every remedy on the same budget.

    python -m training latent-study --data DATA/eth_ucy --runs runs/latent --out training/results \
        --minutes 6 --workers 2

Each variant (a set of `TrainConfig` changes) is trained on one ETH/UCY split's training
scenes for the same wall-clock budget and seed, then scored on that split's VALIDATION
files (never its test scene): the exact validation NLL, the latent diagnostics
(`training.diagnostics`), best-of-20 and most-likely ADE/FDE, and constant velocity. A
variant's result is written to ``<runs>/<variant>/study.json`` as soon as it is done, so a
cut run keeps what it finished; the table (``latent.{json,md}``) is rebuilt from those.
"""

from __future__ import annotations

import json
import multiprocessing
import re
from pathlib import Path
from typing import Any

import torch

from model.export import model_from_checkpoint
from model.graph import build_batch
from training import data as D
from training.config import TrainConfig
from training.diagnostics import latent_diagnostics
from training.evaluate import baseline_errors, displacement_metrics, evaluation_snapshots
from training.train import default_model_config, load_checkpoint, train

# Every variant starts from the remedy-free setting below, whatever the defaults are.
PLAIN: dict[str, Any] = {
    "objective": "elbo",
    "latent_samples": 1,
    "kl_floor": 0.0,
    "mi_weight": 0.0,
    "input_noise": 0.0,
    "kl_schedule": "linear",
    "kl_anneal_steps": 500,
}

# The remedies the training defaults take (TrainConfig), on top of PLAIN.
DEFAULT_REMEDIES: dict[str, Any] = {"input_noise": 0.5, "kl_floor": 0.07}

# Variant name -> changes from PLAIN ("model": ModelConfig changes from the paper's).
VARIANTS: dict[str, dict[str, Any]] = {
    "enumerated z (exact ELBO)": {"latent_samples": 0},
    "sampled z": {},
    "sampled z + KL floor 0.07": {"kl_floor": 0.07},
    "sampled z + sigmoid KL over 2000 steps": {"kl_schedule": "sigmoid", "kl_anneal_steps": 2000},
    "sampled z + MI term": {"mi_weight": 1.0},
    "sampled z + input noise 0.5": {"input_noise": 0.5},
    "exact marginal likelihood": {"objective": "marginal"},
    "sampled z + KL floor + MI + input noise": {"kl_floor": 0.07, "mi_weight": 1.0, "input_noise": 0.5},
    "sampled z + input noise 0.25": {"input_noise": 0.25},
    "sampled z + KL floor 0.5": {"kl_floor": 0.5},
    "sampled z + input noise 0.5 + KL floor 0.07": DEFAULT_REMEDIES,
    "sampled z + KL floor 0.07, N_GMM=2 (beyond the paper)": {"kl_floor": 0.07, "model": {"mixture_components": 2}},
    # Beyond the paper: the heading frame (ModelConfig.frame), with the defaults' remedies.
    "heading frame, no augmentation": {
        **DEFAULT_REMEDIES,
        "rotation_augmentation": False,
        "model": {"frame": "heading"},
    },
    "heading frame + lateral mirror": {
        **DEFAULT_REMEDIES,
        "rotation_augmentation": False,
        "lateral_mirror": True,
        "model": {"frame": "heading"},
    },
}


def slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


def score(
    checkpoint: Path, data_dir: str | Path, split: str, *, stride: int, seed: int, most_likely: str = "expected"
) -> dict[str, Any]:
    """Validation NLL, diagnostics and displacement errors of a checkpoint on the split's val
    files; ``most_likely``: the `ModelConfig.most_likely_latent` the deterministic future is scored with."""
    ckpt = load_checkpoint(checkpoint)
    ckpt["config"] = {**ckpt["config"], "most_likely_latent": most_likely}
    network = model_from_checkpoint(ckpt).eval()
    config = network.config
    snaps = evaluation_snapshots(D.load_eth_ucy(data_dir, split, "val"), config, stride)
    batches = [build_batch([s.scene], config, futures=[s.future]) for s in snaps]
    from model.inference import ScenePredictor

    errors = displacement_metrics(ScenePredictor(network, config), snaps, seed=seed)
    return {
        "best_val_nll": ckpt.get("best_val_nll"),
        "steps": ckpt.get("step"),
        "epochs": ckpt.get("epoch"),
        "latent": latent_diagnostics(network, batches, max_rows=512, seed=seed),
        "val": errors,
        "constant_velocity": baseline_errors(snaps, config)["constant_velocity"],
    }


def run_variant(
    name: str, data_dir: str, runs_dir: str, split: str, minutes: float, seed: int, stride: int, most_likely: str
) -> None:
    torch.set_num_threads(1)
    out = Path(runs_dir) / slug(name)
    changes = {**PLAIN, **VARIANTS[name]}
    model_changes = changes.pop("model", {})
    cfg = TrainConfig(split=split, seed=seed, max_minutes=minutes, patience=1000, **changes)
    summary = train(cfg, data_dir, out, model_cfg=default_model_config(cfg, **model_changes), progress=False)
    result = {"variant": name, "changes": VARIANTS[name], "summary": summary}
    result.update(score(out / "best.pt", data_dir, split, stride=stride, seed=seed, most_likely=most_likely))
    (out / "study.json").write_text(json.dumps(result, indent=1) + "\n")
    print(f"{name}: R2 {result['latent']['endpoint_r2']:.2f} val ADE {result['val']['ade_best_of_20']:.3f}", flush=True)


def study(
    data_dir: str | Path,
    runs_dir: str | Path,
    out_dir: str | Path,
    *,
    split: str = "eth",
    minutes: float = 6.0,
    seed: int = 0,
    stride: int = 2,
    workers: int = 2,
    only: list[str] | None = None,
    table: str = "latent",
    most_likely: str = "expected",
) -> dict[str, Any]:
    names = [n for n in VARIANTS if not only or n in only or slug(n) in only]
    todo = [n for n in names if not (Path(runs_dir) / slug(n) / "study.json").is_file()]
    args = [(n, str(data_dir), str(runs_dir), split, minutes, seed, stride, most_likely) for n in todo]
    if workers > 1 and len(args) > 1:
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            pool.starmap(run_variant, args, chunksize=1)
    else:
        for a in args:
            run_variant(*a)
    return report(runs_dir, out_dir, split=split, minutes=minutes, seed=seed, table=table, most_likely=most_likely)


_MOST_LIKELY = {
    "expected": "the p(z|x)-weighted mean of the 25 latent values' mode futures (the service's default)",
    "argmax": "the mode future of the most probable latent value (the paper's)",
}


def report(
    runs_dir: str | Path,
    out_dir: str | Path,
    *,
    split: str,
    minutes: float,
    seed: int = 0,
    table: str = "latent",
    most_likely: str = "expected",
) -> dict[str, Any]:
    rows = []
    for name in VARIANTS:
        path = Path(runs_dir) / slug(name) / "study.json"
        if path.is_file():
            rows.append(json.loads(path.read_text()))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result = {"split": split, "minutes": minutes, "seed": seed, "most_likely": most_likely, "rows": rows}
    (out / f"{table}.json").write_text(json.dumps(result, indent=1) + "\n")
    lines = [
        "# Latent remedies, same budget",
        "",
        f"`python -m training latent-study`: each variant trained on the `{split}` split's training scenes for "
        f"{minutes:g} minutes (one thread, seed {seed}, two variants at a time on the 2-core machine), scored on the "
        "split's validation files. R² = share of the variance of a person's 100 sampled 4.8 s endpoints explained "
        "by the latent value (mean over 512 rows; `chance` with the labels shuffled). Values = joint latent values "
        "with >= 1% of the mean p(z|x). Spread = p-weighted RMS distance of the 25 z-conditioned most-likely "
        f"endpoints from their mean. Most likely = {_MOST_LIKELY[most_likely]}.",
        "",
        "| variant | steps | val NLL | KL per variable | I(x;z) | values | spread (m) | R² (chance) | "
        "best-of-20 ADE / FDE | most likely ADE / FDE | const. velocity |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lat, val, cv = r["latent"], r["val"], r["constant_velocity"]
        changes = {**PLAIN, **{k: v for k, v in r["changes"].items() if k != "model"}}
        is_default = TrainConfig(**changes) == TrainConfig() and not r["changes"].get("model")
        name = f"**{r['variant']} (default)**" if is_default else r["variant"]
        lines.append(
            f"| {name} | {r['steps']} | {r['best_val_nll']:.2f} | {lat['kl_per_variable']} | "
            f"{lat['mi_p']:.2f} | {lat['values_with_mass']} | {lat['mode_spread']:.2f} | "
            f"{lat['endpoint_r2']:.2f} ({lat['r2_chance']:.2f}) | "
            f"{val['ade_best_of_20']:.3f} / {val['fde_best_of_20']:.3f} | "
            f"{val['ade_most_likely']:.3f} / {val['fde_most_likely']:.3f} | {cv['ade']:.3f} / {cv['fde']:.3f} |"
        )
    (out / f"{table}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return result
