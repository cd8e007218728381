"""The ETH/UCY leave-one-scene-out protocol, baselines, export and the model card.

Protocol: every frame of the test recording(s) is a prediction time; the agents
evaluated there are those with the full window, 8 observed positions (the present
included) and 12 future ones. Every agent visible at the present is in the scene (as a
neighbour), whatever its history. No conditioning agent. Per evaluated agent:
best-of-20 ADE/FDE (20 samples through `model.inference.ScenePredictor`, the path the
service uses), most-likely ADE/FDE, and the exact NLL of the true future positions
(`NHumanModel.log_likelihood`, nats, summed over the 25 latent values). The scene's
number is the mean over its agent-times; the average row is the mean of the scenes.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.config import ModelConfig
from model.export import export, model_from_checkpoint, network_from_artifact
from model.graph import build_batch
from model.inference import Request, ScenePredictor
from model.network import NHumanModel
from training import data as D
from training import metrics as M
from training.config import nba_holdout_every
from training.train import load_checkpoint, read_log

# Published best-of-20 ADE/FDE (metres) on the same protocol, as the papers (and the leak-fixed rerun) report them.
PUBLISHED = {
    "Trajectron++ (published; velocities leak the future)": {"average": (0.19, 0.41)},
    "Trajectron++ (leak fixed)": {
        "eth": (0.67, 1.18),
        "hotel": (0.18, 0.28),
        "univ": (0.30, 0.54),
        "zara1": (0.25, 0.41),
        "zara2": (0.18, 0.32),
        "average": (0.32, 0.55),
    },
    "PECNet": {"average": (0.29, 0.48)},
    "Social GAN": {"average": (0.58, 1.18)},
}
PUBLISHED_MOST_LIKELY = {"Trajectron++ (most likely)": {"average": (0.38, 0.93)}}


def evaluation_snapshots(recordings: Sequence[D.Recording], config: ModelConfig, stride: int = 1) -> list[D.Snapshot]:
    """Snapshots whose non-NaN futures are exactly the agents with the full window
    (``history_length`` observed positions, present included, and ``horizon`` future ones)."""
    return D.all_snapshots(
        recordings,
        history_points=config.history_length + 1,
        horizon=config.horizon,
        min_history_points=config.history_length,
        stride=stride,
    )


def _targets(snap: D.Snapshot) -> np.ndarray:
    return np.nonzero(np.isfinite(snap.future).all(axis=(1, 2)))[0]


def baseline_errors(snaps: Sequence[D.Snapshot], config: ModelConfig) -> dict[str, dict[str, float]]:
    """Constant velocity and linear least squares over the 8 observed positions."""
    out = {}
    for name, fn in (("constant_velocity", M.constant_velocity), ("linear", M.linear_fit)):
        ade, fde = [], []
        for snap in snaps:
            for a in _targets(snap):
                pred = fn(snap.scene.agents[a].history[-config.history_length :], config.horizon)
                e_ade, e_fde = M.displacement_errors(pred[None], snap.future[a])
                ade.append(e_ade[0])
                fde.append(e_fde[0])
        out[name] = {"ade": float(np.mean(ade)), "fde": float(np.mean(fde)), "count": len(ade)}
    return out


def displacement_metrics(
    predictor: ScenePredictor,
    snaps: Sequence[D.Snapshot],
    *,
    samples: int = 20,
    seed: int = 0,
    chunk: int = 64,
    most_likely: bool = True,
) -> dict[str, Any]:
    """Best-of-N and (``most_likely``) most-likely ADE/FDE (metres) of a predictor on
    snapshots, and the agent count. Snapshot ``i`` draws with seed ``seed + i``."""
    best_ade, best_fde = [], []
    for start in range(0, len(snaps), chunk):
        part = snaps[start : start + chunk]
        reqs = [Request(s.scene, num_samples=samples, seed=seed + start + i) for i, s in enumerate(part)]
        for snap, pred_s in zip(part, predictor.predict(reqs), strict=True):
            by_id_s = {p.agent_id: p for p in pred_s.predictions}
            for a in _targets(snap):
                b_ade, b_fde = M.best_of_n(by_id_s[snap.scene.agents[a].id].samples, snap.future[a])
                best_ade.append(b_ade)
                best_fde.append(b_fde)
    out: dict[str, Any] = {
        "ade_best_of_20" if samples == 20 else f"ade_best_of_{samples}": float(np.mean(best_ade)),
        "fde_best_of_20" if samples == 20 else f"fde_best_of_{samples}": float(np.mean(best_fde)),
    }
    if most_likely:
        out["ade_most_likely"], out["fde_most_likely"] = most_likely_errors(predictor, snaps, chunk=chunk)
    return {**out, "count": len(best_ade)}


def most_likely_errors(
    predictor: ScenePredictor, snaps: Sequence[D.Snapshot], *, chunk: int = 64
) -> tuple[float, float]:
    """Mean ADE and FDE (metres) of the predictor's `most_likely` future over the evaluated agents."""
    ade, fde = [], []
    for start in range(0, len(snaps), chunk):
        part = snaps[start : start + chunk]
        for snap, pred in zip(part, predictor.predict([Request(s.scene, most_likely=True) for s in part]), strict=True):
            by_id = {p.agent_id: p for p in pred.predictions}
            for a in _targets(snap):
                e_ade, e_fde = M.displacement_errors(by_id[snap.scene.agents[a].id].samples, snap.future[a])
                ade.append(float(e_ade[0]))
                fde.append(float(e_fde[0]))
    return float(np.mean(ade)), float(np.mean(fde))


def with_most_likely_latent(network: NHumanModel, choice: str) -> NHumanModel:
    """The same weights under another `ModelConfig.most_likely_latent` (evaluation rows)."""
    other = NHumanModel(replace(network.config, most_likely_latent=choice))
    other.load_state_dict(network.state_dict())
    return other.eval()


def latent_r2(
    predictor: ScenePredictor,
    snaps: Sequence[D.Snapshot],
    *,
    samples: int = 200,
    max_snapshots: int = 100,
    seed: int = 0,
) -> dict[str, float]:
    """Through the service's predictor: the share of the variance of each evaluated agent's
    ``samples`` sampled endpoints explained by their latent values (one-way R²), averaged over
    the agents of up to ``max_snapshots`` evenly spaced snapshots; ``chance``: labels shuffled."""
    from training.diagnostics import one_way_r2

    pick = np.unique(np.linspace(0, len(snaps) - 1, min(max_snapshots, len(snaps))).astype(int))
    rng = np.random.default_rng([seed, 9])
    r2, chance = [], []
    for i in pick:
        snap = snaps[i]
        [answer] = predictor.predict([Request(snap.scene, num_samples=samples, seed=seed + int(i))])
        by_id = {p.agent_id: p for p in answer.predictions}
        for a in _targets(snap):
            pred = by_id[snap.scene.agents[a].id]
            ends, labels = np.asarray(pred.samples)[:, -1], np.asarray(pred.latent)
            r2.append(one_way_r2(ends, labels))
            chance.append(one_way_r2(ends, rng.permutation(labels)))
    return {"latent_endpoint_r2": float(np.mean(r2)), "latent_endpoint_r2_chance": float(np.mean(chance))}


def model_errors(
    network: NHumanModel, snaps: Sequence[D.Snapshot], *, samples: int = 20, seed: int = 0, chunk: int = 64
) -> dict[str, float]:
    """Best-of-N and most-likely ADE/FDE and the exact NLL of one model on snapshots."""
    config = network.config
    network.eval()
    predictor = ScenePredictor(network, config)
    result = displacement_metrics(predictor, snaps, samples=samples, seed=seed, chunk=chunk)
    if predictor.latent_sampling != "independent":  # the paper's sampling, beside the default
        paper_sampling = ScenePredictor(network, config, latent_sampling="independent")
        independent = displacement_metrics(
            paper_sampling, snaps, samples=samples, seed=seed, chunk=chunk, most_likely=False
        )
        for key in ("ade", "fde"):
            result[f"{key}_best_of_{samples}_independent"] = independent[f"{key}_best_of_{samples}"]
    if config.most_likely_latent != "argmax":  # the paper's most-likely row, beside the default
        paper = ScenePredictor(with_most_likely_latent(network, "argmax"), config)
        result["ade_most_likely_argmax"], result["fde_most_likely_argmax"] = most_likely_errors(
            paper, snaps, chunk=chunk
        )
    result.update(latent_r2(predictor, snaps, seed=seed))
    nll = []
    for start in range(0, len(snaps), chunk):
        part = snaps[start : start + chunk]
        batch = build_batch([s.scene for s in part], config, futures=[s.future for s in part])
        with torch.no_grad():
            nll.extend((-network.log_likelihood(batch.network_inputs(), batch.future)).tolist())
    count = result.pop("count")
    return {**result, "nll": float(np.mean(nll)), "count": count}


def evaluate_split(
    data_dir: str | Path,
    split: str,
    checkpoint: str | Path | None,
    *,
    samples: int = 20,
    seed: int = 0,
    dataset: str = "eth_ucy",
    stride: int = 1,
    artifact: str | Path | None = None,
    train_info: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Baselines and (if a checkpoint or an artifact is given) the model on one split's
    held-out part: an ETH/UCY split's test scene, or the NBA validation games (``split`` is
    then ignored). An artifact carries no training record: ``train_info`` is reported as its."""
    config = ModelConfig()
    network = None
    train_info = dict(train_info or {})
    if artifact is not None:
        network, _ = network_from_artifact(artifact)
        config = network.config
    elif checkpoint is not None:
        ckpt = load_checkpoint(checkpoint)
        network = model_from_checkpoint(ckpt)
        config = network.config
        train_info = {k: ckpt.get(k) for k in ("epoch", "step", "best_val_nll", "wall_s")}
        train_info["checkpoint"] = "/".join(Path(checkpoint).parts[-3:])  # runs/<split>/best.pt
        log = Path(checkpoint).parent / "metrics.jsonl"
        if log.is_file():
            ends = [r for r in read_log(log) if r.get("kind") == "end"]
            if ends:
                train_info["run_wall_s"] = ends[-1]["wall_s"]
                train_info["run_epochs"] = ends[-1]["epochs"]
                train_info["stop_reason"] = ends[-1]["stop_reason"]
    if dataset == "nba":
        if checkpoint is None:
            raise ValueError("NBA evaluation needs a checkpoint (its horizon and node types)")
        recordings = D.load_nba(data_dir, "val", ckpt["train_config"].get("nba_types", "team_role"))
    else:
        recordings = D.load_eth_ucy(data_dir, split, "test")
    snaps = evaluation_snapshots(recordings, config, stride)
    result: dict[str, Any] = {"split": split, "baselines": baseline_errors(snaps, config)}
    if network is not None:
        t0 = time.monotonic()
        result["model"] = model_errors(network, snaps, samples=samples, seed=seed)
        result["model"]["eval_wall_s"] = time.monotonic() - t0
        result["training"] = train_info
    return result


def evaluate_runs(
    data_dir: str | Path,
    runs: str | Path,
    splits: Sequence[str],
    out_dir: str | Path,
    *,
    samples: int = 20,
    seed: int = 0,
    threads: int = 1,
    artifacts: str | Path | None = None,
) -> dict[str, Any]:
    """Every split (``<runs>/<split>/best.pt`` when it exists), to JSON and Markdown. A split
    without a run, or not among ``splits``, keeps the entry ``out_dir/eth_ucy.json`` already
    holds for it (each names its checkpoint and training), so one retrained split updates
    only its own. ``artifacts``: score the exported ``<artifacts>/<split>.pt`` instead (the
    shipped models, e.g. under new inference code), keeping each entry's training record."""
    torch.set_num_threads(threads)
    out_dir = Path(out_dir)
    previous_file = out_dir / "eth_ucy.json"
    previous = json.loads(previous_file.read_text()) if previous_file.is_file() else {}
    results = dict(previous)
    for split in splits:
        if artifacts is not None:
            results[split] = evaluate_split(
                data_dir,
                split,
                None,
                samples=samples,
                seed=seed,
                artifact=Path(artifacts) / f"{split}.pt",
                train_info=previous.get(split, {}).get("training"),
            )
            print(json.dumps(results[split]))
            continue
        ckpt = Path(runs) / split / "best.pt"
        if not ckpt.is_file() and "model" in previous.get(split, {}):
            print(json.dumps({"split": split, "kept": str(previous_file)}))  # already in results
            continue
        results[split] = evaluate_split(data_dir, split, ckpt if ckpt.is_file() else None, samples=samples, seed=seed)
        print(json.dumps(results[split]))
    order = [*D.ETH_UCY_SPLITS, *sorted(set(results) - set(D.ETH_UCY_SPLITS))]
    results = {s: results[s] for s in order if s in results}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "eth_ucy.json").write_text(json.dumps(results, indent=1) + "\n")
    (out_dir / "eth_ucy.md").write_text(markdown_table(results))
    return results


def _fmt(pair: tuple[float, float] | None) -> str:
    return "–" if pair is None else f"{pair[0]:.2f} / {pair[1]:.2f}"


def markdown_table(results: dict[str, Any]) -> str:
    """Per-scene ADE/FDE table (ours, baselines, published) and a second one for NLL."""
    scenes = list(results)
    with_model = [s for s in scenes if "model" in results[s]]

    def avg(rows: list[tuple[float, float]]) -> tuple[float, float] | None:
        return (float(np.mean([r[0] for r in rows])), float(np.mean([r[1] for r in rows]))) if rows else None

    def ours(key_ade: str, key_fde: str) -> list[str]:
        cells = [
            _fmt((results[s]["model"][key_ade], results[s]["model"][key_fde])) if s in with_model else "not trained"
            for s in scenes
        ]
        complete = len(with_model) == len(scenes)
        mean = avg([(results[s]["model"][key_ade], results[s]["model"][key_fde]) for s in with_model])
        return [*cells, _fmt(mean) if complete else f"{_fmt(mean)} (of {len(with_model)})"]

    def baseline(name: str) -> list[str]:
        pairs = [(results[s]["baselines"][name]["ade"], results[s]["baselines"][name]["fde"]) for s in scenes]
        return [*[_fmt(p) for p in pairs], _fmt(avg(pairs))]

    def published(table: dict[str, tuple[float, float]]) -> list[str]:
        return [_fmt(table.get(s)) for s in scenes] + [_fmt(table.get("average"))]

    def paper_row(label: str, key_ade: str, key_fde: str) -> list[str]:
        """A row beside ours (the paper's setting), where every scored split has it."""
        if not (with_model and all(key_ade in results[s]["model"] for s in with_model)):
            return []
        return [f"| {label} | " + " | ".join(ours(key_ade, key_fde)) + " |\n"]

    header = "| method | " + " | ".join(scenes) + " | average |\n"
    rule = "|---" * (len(scenes) + 2) + "|\n"
    lines = [
        "# ETH/UCY leave-one-scene-out: ADE / FDE (metres)\n\n",
        "8 observed positions (3.2 s, present included), 12 predicted (4.8 s); agents with the full window only; ",
        "trained on the four other scenes. Produced by `python -m training evaluate`; published numbers are as ",
        "quoted from their papers (Trajectron++ leak-fixed: as rerun by later work), not rerun here.\n\n",
        "## Best of 20 samples\n\n",
        header,
        rule,
        "| **nhuman (ours: z stratified over p(z\\|x))** | "
        + " | ".join(ours("ade_best_of_20", "fde_best_of_20"))
        + " |\n",
    ]
    lines += paper_row(
        "nhuman, z drawn independently (the paper's sampling)",
        "ade_best_of_20_independent",
        "fde_best_of_20_independent",
    )
    for name, table in PUBLISHED.items():
        lines.append(f"| {name} | " + " | ".join(published(table)) + " |\n")
    lines += [
        "\n## Deterministic (most likely; baselines)\n\n",
        header,
        rule,
        "| **nhuman most likely (ours: p(z\\|x)-weighted mean of the latent values' mode futures)** | "
        + " | ".join(ours("ade_most_likely", "fde_most_likely"))
        + " |\n",
    ]
    lines += paper_row("nhuman most likely, argmax z (the paper's)", "ade_most_likely_argmax", "fde_most_likely_argmax")
    lines += [
        "| constant velocity (ours) | " + " | ".join(baseline("constant_velocity")) + " |\n",
        "| linear least squares (ours) | " + " | ".join(baseline("linear")) + " |\n",
    ]
    for name, table in PUBLISHED_MOST_LIKELY.items():
        lines.append(f"| {name} | " + " | ".join(published(table)) + " |\n")
    lines += [
        "\n## Exact NLL of the true future positions (nats per agent, lower is better) and counts\n\n",
        "Latent R²: share of the variance of an agent's 200 sampled endpoints explained by the latent value "
        "(mean over the agents of up to 100 evenly spaced snapshots; chance: labels shuffled).\n\n",
        "| scene | NLL | latent R² (chance) | evaluated agent-times | training wall time (s) | epochs run | "
        "stopped by | best epoch |\n",
        "|---|---|---|---|---|---|---|---|\n",
    ]
    for s in scenes:
        r = results[s]
        if "model" in r:
            t = r["training"]
            wall = t.get("run_wall_s", t.get("wall_s")) or 0
            r2 = r["model"].get("latent_endpoint_r2")
            r2_cell = f"{r2:.2f} ({r['model']['latent_endpoint_r2_chance']:.2f})" if r2 is not None else "–"
            lines.append(
                f"| {s} | {r['model']['nll']:.2f} | {r2_cell} | {r['model']['count']} | {wall:.0f} | "
                f"{t.get('run_epochs', '')} | {t.get('stop_reason', '')} | {t.get('epoch')} |\n"
            )
        else:
            lines.append(f"| {s} | not trained | – | {r['baselines']['linear']['count']} | – | – | – | – |\n")
    return "".join(lines)


# Export and model card ----------------------------------------------------------------


def export_checkpoint(
    checkpoint: str | Path, out: str | Path, *, name: str, version: str, extra: dict[str, Any] | None = None
) -> dict[str, Any]:
    network = model_from_checkpoint(load_checkpoint(checkpoint))
    return export(network, out, name=name, version=version, extra=extra)


def sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def evaluate_nba(
    data_dir: str | Path,
    checkpoint: str | Path,
    out_dir: str | Path,
    *,
    samples: int = 20,
    seed: int = 0,
    stride: int = 5,
    threads: int = 1,
    compare: Sequence[str | Path] = (),
) -> dict[str, Any]:
    """The NBA validation games (the test games are held back), every ``stride``-th frame;
    ``compare``: other runs' checkpoints (e.g. the paper's setting), scored the same way."""
    torch.set_num_threads(threads)
    result = evaluate_split(data_dir, "nba_val", checkpoint, samples=samples, seed=seed, dataset="nba", stride=stride)
    result["frame_stride"] = stride
    result["compared"] = {}
    for other in compare:
        scored = evaluate_split(data_dir, "nba_val", other, samples=samples, seed=seed, dataset="nba", stride=stride)
        train_config = load_checkpoint(other).get("train_config", {})
        result["compared"][Path(other).parent.name] = {**scored, "train_config": train_config}
    ckpt = load_checkpoint(checkpoint)
    result["run"], result["train_config"] = Path(checkpoint).parent.name, ckpt.get("train_config", {})
    if ckpt["train_config"].get("nba_types", "team_role") == "team_role":
        # The same model and players, every player typed as a forward of his team: do the roles help?
        network = model_from_checkpoint(ckpt).eval()
        snaps = [as_forwards(s) for s in evaluation_snapshots(D.load_nba(data_dir, "val"), network.config, stride)]
        predictor = ScenePredictor(network, network.config)
        result["model_all_forwards"] = displacement_metrics(predictor, snaps, samples=samples, seed=seed)
    print(json.dumps(result))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "nba.json").write_text(json.dumps(result, indent=1) + "\n")
    m, b = result["model"], result["baselines"]
    cfg = ckpt["config"]
    lines = [
        "# NBA (Cleveland starters, 5 Hz): validation games\n\n",
        f"{cfg['history_length']} observed positions ({cfg['history_length'] * cfg['dt']:.1f} s, present included), ",
        f"{cfg['horizon']} predicted ({cfg['horizon'] * cfg['dt']:.1f} s); every {stride}th frame of the 4 validation ",
        "games (the 5 test games are held back and not in the data); metres. Produced by ",
        "`python -m training evaluate --dataset nba`",
        f" `--compare {','.join(result['compared'])}`" if result["compared"] else "",
        f". {_stopping(result)}\n\n",
        "| method | ADE / FDE (m) | NLL (nats) | agent-times |\n|---|---|---|---|\n",
        f"| nhuman best of {samples} | {_fmt((m['ade_best_of_20'], m['fde_best_of_20']))} | {m['nll']:.2f} | "
        f"{m['count']} |\n"
        if samples == 20
        else "",
        f"| nhuman best of {samples}, z drawn independently (the paper's sampling) | "
        f"{_fmt((m[f'ade_best_of_{samples}_independent'], m[f'fde_best_of_{samples}_independent']))} | | "
        f"{m['count']} |\n"
        if f"ade_best_of_{samples}_independent" in m
        else "",
        f"| nhuman most likely | {_fmt((m['ade_most_likely'], m['fde_most_likely']))} | | {m['count']} |\n",
        f"| nhuman most likely, argmax z (the paper's) | "
        f"{_fmt((m['ade_most_likely_argmax'], m['fde_most_likely_argmax']))} | | {m['count']} |\n"
        if "ade_most_likely_argmax" in m
        else "",
        *_forwards_rows(result, samples),
        *_compared_rows(result, samples),
        f"| constant velocity | {_fmt((b['constant_velocity']['ade'], b['constant_velocity']['fde']))} | | "
        f"{b['constant_velocity']['count']} |\n",
        f"| linear least squares | {_fmt((b['linear']['ade'], b['linear']['fde']))} | | {b['linear']['count']} |\n",
    ]
    (out_dir / "nba.md").write_text("".join(lines))
    return result


def _stopping(result: dict[str, Any]) -> str:
    """Which data each run was early-stopped on, and its best NLL there."""
    runs = {f"`{result['run']}`": (result["training"], result["train_config"])}
    runs.update({f"`{n}`": (r["training"], r["train_config"]) for n, r in result["compared"].items()})
    parts = []
    for name, (training, cfg) in runs.items():
        k = nba_holdout_every(cfg)
        on = f"every {k}th training example, held out" if k else "the validation games"
        best = training.get("best_val_nll")
        parts.append(f"{name} on {on}" + (f" (best NLL there {best:.2f})" if best is not None else ""))
    return "Early stopping: " + "; ".join(parts) + "."


def _compared_rows(result: dict[str, Any], samples: int) -> list[str]:
    rows = []
    for name, run in result.get("compared", {}).items():
        m = run["model"]
        mirror = "with" if run["train_config"].get("mirror_augmentation") else "without"
        label = f"run `{name}` ({mirror} mirror augmentation)"
        rows += [
            f"| {label}, best of {samples} | {_fmt((m[f'ade_best_of_{samples}'], m[f'fde_best_of_{samples}']))} | "
            f"{m['nll']:.2f} | {m['count']} |\n",
            f"| {label}, most likely | {_fmt((m['ade_most_likely'], m['fde_most_likely']))} | | {m['count']} |\n",
        ]
    return rows


def as_forwards(snap: D.Snapshot) -> D.Snapshot:
    """The snapshot with every player typed as a forward of his own team."""
    agents = tuple(replace(a, type=a.type.split("_")[0] + "_FORWARD") for a in snap.scene.agents)
    return replace(snap, scene=replace(snap.scene, agents=agents))


def _forwards_rows(result: dict[str, Any], samples: int) -> list[str]:
    f = result.get("model_all_forwards")
    if not f:
        return []
    return [
        f"| nhuman best of {samples}, every player typed as his team's forward | "
        f"{_fmt((f[f'ade_best_of_{samples}'], f[f'fde_best_of_{samples}']))} | | {f['count']} |\n",
        f"| nhuman most likely, every player typed as his team's forward | "
        f"{_fmt((f['ade_most_likely'], f['fde_most_likely']))} | | {f['count']} |\n",
    ]


def card_metrics(result: dict[str, Any]) -> dict[str, Any]:
    """An evaluation entry's numbers as an artifact's metadata and card list them: the
    model's, then each baseline's (``<baseline>_ade``...)."""
    metrics = {f"{k}": v for k, v in result.get("model", {}).items() if isinstance(v, int | float)}
    for name, values in result.get("baselines", {}).items():
        metrics.update({f"{name}_{k}": v for k, v in values.items() if k != "count"})
    return metrics


def _metric_rows(metrics: dict[str, Any]) -> str:
    return "\n".join(f"| {k} | {v:.3f} |" if isinstance(v, float) else f"| {k} | {v} |" for k, v in metrics.items())


def update_card_metrics(card: str | Path, metrics: dict[str, Any]) -> None:
    """Replace the table under a model card's "## Metrics" heading (a rescored artifact)."""
    card = Path(card)
    text = card.read_text()
    head, rule, rest = text.partition("## Metrics")
    if not rule:
        raise ValueError(f"{card}: no '## Metrics' section")
    header = "\n| metric | value |\n|---|---|\n"
    title, _, table = rest.partition(header)
    old_rows = list(itertools.takewhile(lambda line: line.startswith("|"), table.splitlines(keepends=True)))
    after = table[sum(map(len, old_rows)) :]  # whatever follows the table stays
    card.write_text(f"{head}{rule}{title}{header}{_metric_rows(metrics)}\n{after}")


def update_card_file_rows(artifact: str | Path, card: str | Path) -> None:
    """Set the sha256 and size rows of a model card to the artifact's (after a re-export)."""
    artifact, card = Path(artifact), Path(card)
    lines = card.read_text().splitlines()
    rows = {"sha256": f"| sha256 | `{sha256(artifact)}` |", "size": f"| size | {artifact.stat().st_size} bytes |"}
    for i, line in enumerate(lines):
        for key, row in rows.items():
            if line.startswith(f"| {key} |"):
                lines[i] = row
    card.write_text("\n".join(lines) + "\n")


def write_model_card(
    artifact: str | Path,
    card: str | Path,
    *,
    title: str,
    data: str,
    command: str,
    metrics: dict[str, Any],
    training: dict[str, Any],
) -> None:
    """A Markdown model card beside the artifact: data, command, metrics, sha256, wall time."""
    artifact = Path(artifact)
    meta_lines = _metric_rows(metrics)
    train_lines = "\n".join(f"| {k} | {v} |" for k, v in training.items())
    text = f"""# {title}

| | |
|---|---|
| file | `{artifact.name}` |
| sha256 | `{sha256(artifact)}` |
| size | {artifact.stat().st_size} bytes |

## Data and splits

{data}

## Reproduce

```
{command}
```

## Training

| | |
|---|---|
{train_lines}

## Metrics (held-out data; metres, nats)

| metric | value |
|---|---|
{meta_lines}
"""
    Path(card).write_text(text)
