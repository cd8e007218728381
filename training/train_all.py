"""Train every shipped model: the five ETH/UCY leave-one-out splits and NBA, two at a time.

    python -m training train-all --eth-ucy DATA/eth_ucy --nba DATA/nba/cle_starters_5hz --runs runs

Each run trains on one thread until its validation NLL stops improving (``--patience``
epochs) or its budget (``--minutes``) is spent; ``--workers`` runs go at once. A finished
run is skipped: its log ends with an "end" record that early stopping with at least this
``--patience`` wrote, or that a budget at least ``--minutes`` wrote. An interrupted run, one
stopped by a smaller budget, or one stopped early by a smaller ``--patience`` goes on from
its ``last.pt`` (within what is left of ``--minutes``). Settings beyond the
defaults are the ones below, the same for every run; ``--heading-frame`` trains the
pedestrian splits in the heading frame (``ModelConfig.frame``) with the lateral mirror in
place of the rotation augmentation.
"""

from __future__ import annotations

import json
import multiprocessing
from pathlib import Path

from model.config import ModelConfig
from training.config import TrainConfig
from training.train import default_model_config, read_log, train

SPLITS = ("eth", "hotel", "univ", "zara1", "zara2")


def run_config(
    name: str, patience: int, minutes: float, seed: int, heading: bool = False
) -> tuple[TrainConfig, ModelConfig]:
    base = TrainConfig(patience=patience, max_minutes=minutes, seed=seed, max_epochs=1000)
    if name == "nba":
        cfg = base.replace(dataset="nba", rotation_augmentation=False, mirror_augmentation=True, frame_stride=5)
        return cfg, default_model_config(cfg)
    if heading:
        cfg = base.replace(split=name, rotation_augmentation=False, lateral_mirror=True)
        return cfg, default_model_config(cfg, frame="heading")
    cfg = base.replace(split=name)
    return cfg, default_model_config(cfg)


def finished(run_dir: Path, minutes: float, patience: int | None = None) -> bool:
    log = run_dir / "metrics.jsonl"
    ends = [r for r in read_log(log) if r.get("kind") == "end"] if log.is_file() else []
    if not ends:
        return False
    last = ends[-1]
    # A run cut by its clock goes on when the budget is raised, one stopped early when the
    # patience is (its config.json: the settings of its last start); any other stop is final.
    if last.get("stop_reason") == "max_minutes":
        return float(last.get("wall_s", 0.0)) >= minutes * 60 - 1
    if last.get("stop_reason") == "early_stopping" and patience is not None:
        return patience <= json.loads((run_dir / "config.json").read_text())["train"]["patience"]
    return True


def run_one(name: str, data: str, runs: str, patience: int, minutes: float, seed: int, heading: bool = False) -> dict:
    out = Path(runs) / name
    if finished(out, minutes, patience):
        return {"run": name, "skipped": "finished"}
    cfg, model_cfg = run_config(name, patience, minutes, seed, heading)
    last = out / "last.pt"
    summary = train(cfg, data, out, model_cfg=model_cfg, resume=last if last.is_file() else None, progress=False)
    print(json.dumps({"run": name, **summary}), flush=True)
    return {"run": name, **summary}


def train_all(
    eth_ucy: str | None,
    nba: str | None,
    runs: str,
    *,
    only: list[str] | None = None,
    patience: int = 10,
    minutes: float = 60.0,
    workers: int = 2,
    seed: int = 0,
    heading: bool = False,
) -> list[dict]:
    jobs = []
    if nba:  # the longest run first, so that the others fill the second core around it
        jobs.append(("nba", nba))
    if eth_ucy:
        jobs += [(s, eth_ucy) for s in SPLITS]
    jobs = [(n, d, runs, patience, minutes, seed, heading) for n, d in jobs if not only or n in only]
    if workers > 1 and len(jobs) > 1:
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            return pool.starmap(run_one, jobs, chunksize=1)
    return [run_one(*j) for j in jobs]
