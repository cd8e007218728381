"""A fork with two clean modes: the sanity check that the latent carries them.

Every person walks along +x at about 1.2 m/s; at the present they take the left or the
right branch (+-45 degrees) with equal probability, and nothing in the history tells
which. A model whose latent carries the modes puts about half of p(z|x) on latent values
whose most-likely future goes left and half on those going right; a collapsed one sends
every z's most-likely future down the same branch (or between the two).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from model.config import ModelConfig
from model.graph import Agent, GraphBatch, Scene, build_batch
from model.network import NHumanModel
from training.diagnostics import most_likely_endpoints, sampled_endpoints

SPEED = 1.2  # m/s
TURN = np.pi / 4  # each branch's heading from +x


def fork_batch(count: int, config: ModelConfig, seed: int, noise: float = 0.03) -> tuple[GraphBatch, np.ndarray]:
    """``count`` one-person scenes at the fork -> a batch with futures and the branch of each (+1 left, -1 right)."""
    rng = np.random.default_rng(seed)
    dt, t, s = config.dt, config.history_length, config.horizon
    scenes, futures, branches = [], [], []
    for _ in range(count):
        start = rng.uniform(-5, 5, size=2)
        past = start + np.outer(np.arange(-t + 1, 1) * SPEED * dt, [1.0, 0.0])  # (T, 2), last = present
        past = past + rng.normal(0, noise, past.shape)
        branch = 1 if rng.random() < 0.5 else -1
        heading = np.array([np.cos(TURN), branch * np.sin(TURN)])
        future = past[-1] + np.outer(np.arange(1, s + 1) * SPEED * dt, heading) + rng.normal(0, noise, (s, 2))
        scenes.append(Scene((Agent("p", "PEDESTRIAN", past),)))
        futures.append(future[None])
        branches.append(branch)
    return build_batch(scenes, config, futures=futures, validate=False), np.array(branches)


@torch.no_grad()
def fork_report(model: NHumanModel, batch: GraphBatch, *, samples: int = 20, seed: int = 0) -> dict[str, Any]:
    """Mass of p(z|x) on latent values whose most-likely endpoint turns left / right (mean over
    rows), and the share of rows whose best-of-``samples`` has a sample on each branch
    (lateral endpoint beyond half the branch's offset)."""
    model.eval()
    inputs = batch.network_inputs()
    x = model.encode(*inputs)
    p = model.joint_log_prior(model.prior_logits(x, inputs[5])).exp()  # (B, Z)
    horizon = batch.future.shape[1]
    lateral = most_likely_endpoints(model, inputs, x, horizon)[..., 1]  # (B, Z) metres
    offset = SPEED * horizon * model.config.dt * np.sin(TURN)
    left = float((p * (lateral > offset / 2)).sum(dim=1).mean())
    right = float((p * (lateral < -offset / 2)).sum(dim=1).mean())
    ends, _ = sampled_endpoints(model, inputs, samples, horizon, torch.Generator().manual_seed(seed))
    ends = ends[..., 1]  # (B, samples) lateral
    both = ((ends > offset / 2).any(dim=1) & (ends < -offset / 2).any(dim=1)).float().mean()
    return {"mass_left": left, "mass_right": right, "both_branches_covered": float(both)}
