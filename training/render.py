"""Pictures as in the paper: a scene's sampled futures coloured by latent value.

    python -m training render --checkpoint runs/eth/best.pt --data DATA/eth_ucy --split eth --out fig.png

Histories are solid grey lines ending in a dot (the present), true futures dashed
black, samples thin lines whose colour is the joint latent value z (25 colours).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model.export import model_from_checkpoint
from model.inference import Request, ScenePredictor
from training import data as D
from training.evaluate import evaluation_snapshots
from training.train import load_checkpoint


def pick_snapshot(snaps: list[D.Snapshot], min_agents: int = 3) -> D.Snapshot:
    """The snapshot with the most evaluated agents that move (ties: earliest)."""

    def score(s: D.Snapshot) -> float:
        full = np.isfinite(s.future).all(axis=(1, 2))
        moving = [np.linalg.norm(s.future[a, -1] - s.scene.agents[a].history[-1]) > 1.0 for a in np.nonzero(full)[0]]
        return sum(moving) + 0.01 * len(s.scene.agents)

    good = [s for s in snaps if len(s.scene.agents) >= min_agents] or snaps
    return max(good, key=score)


def render(
    checkpoint: str | Path,
    snapshot: D.Snapshot,
    out: str | Path,
    *,
    samples: int = 50,
    seed: int = 0,
    title: str = "",
    court: bool = False,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    network = model_from_checkpoint(load_checkpoint(checkpoint)).eval()
    predictor = ScenePredictor(network, network.config)
    [pred] = predictor.predict([Request(snapshot.scene, num_samples=samples, seed=seed)])
    cmap = plt.get_cmap("tab20", network.config.num_latents)
    fig, ax = plt.subplots(figsize=(7, 6) if not court else (9, 5))
    full = np.isfinite(snapshot.future).all(axis=(1, 2))
    by_id = {p.agent_id: p for p in pred.predictions}
    for i, agent in enumerate(snapshot.scene.agents):
        h = agent.history
        ax.plot(h[:, 0], h[:, 1], "-", color="0.45", lw=1.5, zorder=3)
        ax.plot(h[-1, 0], h[-1, 1], "o", color="0.2", ms=4, zorder=4)
        if not full[i]:
            continue
        p = by_id[agent.id]
        for k in range(len(p.samples)):
            path = np.concatenate([h[-1:], p.samples[k]])
            ax.plot(path[:, 0], path[:, 1], "-", color=cmap(int(p.latent[k])), lw=0.7, alpha=0.6, zorder=2)
        truth = np.concatenate([h[-1:], snapshot.future[i]])
        ax.plot(truth[:, 0], truth[:, 1], "--", color="k", lw=1.3, zorder=5)
        if court:
            ax.annotate(agent.type, h[-1], fontsize=7, xytext=(3, 3), textcoords="offset points")
    if court:
        ax.set_xlim(0, D.COURT_LENGTH_M)
        ax.set_ylim(0, D.COURT_WIDTH_M)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or f"{snapshot.source}, frame {snapshot.frame}: {samples} samples per agent, colour = z")
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def render_from_data(
    checkpoint: str | Path,
    data_dir: str | Path,
    out: str | Path,
    *,
    dataset: str = "eth_ucy",
    split: str = "eth",
    frame: int | None = None,
    samples: int = 50,
    seed: int = 0,
) -> D.Snapshot:
    """Render one held-out snapshot (the given frame, or the busiest one with movement)."""
    ckpt = load_checkpoint(checkpoint)
    network = model_from_checkpoint(ckpt)
    if dataset == "nba":
        recordings = D.load_nba(data_dir, "val", ckpt["train_config"].get("nba_types", "team_role"))
    else:
        recordings = D.load_eth_ucy(data_dir, split, "test")
    snaps = evaluation_snapshots(recordings, network.config, stride=1 if dataset != "nba" else 5)
    if frame is not None:
        snaps = [s for s in snaps if s.frame == frame] or snaps
    snap = pick_snapshot(snaps)
    render(checkpoint, snap, out, samples=samples, seed=seed, court=dataset == "nba")
    return snap
