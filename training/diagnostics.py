"""Is the latent used? Diagnostics of z on held-out rows, logged at every validation.

- ``kl_per_variable``: KL(q(z_k|x,y) || p(z_k|x)) per latent variable, nats, mean over rows.
- ``mi_p``: mutual information I(x; z) of the joint latent under p(z|x) over the rows.
- ``entropy_q`` / ``entropy_p``: mean entropy of the joint q(z|x,y) and p(z|x), nats.
- ``values_with_mass``: joint values whose mean p(z|x) is at least 1%.
- ``mode_spread``: p-weighted RMS distance (m) of the z-conditioned most-likely endpoints
  from their p-weighted mean: 0 when every z predicts the same future.
- ``endpoint_r2``: per row, the share of the variance of sampled endpoints explained by
  the latent value (one-way R² over the latent groups), averaged over rows; ``r2_chance``
  is the same statistic with the latent labels shuffled.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from model.graph import GraphBatch
from model.network import NHumanModel


def one_way_r2(points: np.ndarray, groups: np.ndarray) -> float:
    """Share of the spread of points (N, 2) explained by their group labels (N,)."""
    centred = points - points.mean(axis=0)
    total = float((centred**2).sum())
    if total <= 0:
        return 0.0
    between = 0.0
    for g in np.unique(groups):
        member = groups == g
        between += member.sum() * float((centred[member].mean(axis=0) ** 2).sum())
    return between / total


@torch.no_grad()
def most_likely_endpoints(model: NHumanModel, inputs: tuple[torch.Tensor, ...], x: torch.Tensor, horizon: int):
    """The most-likely future of every (row, joint z), decoded with the mode at each step ->
    endpoints (B, Z, 2), metres relative to each row's present."""
    b, z = x.shape[0], model.latent_onehots.shape[0]
    rows = torch.arange(b).repeat_interleave(z)
    actions = model._decode_all(
        x, inputs[5], rows, torch.arange(z).repeat(b), inputs[0][:, -1, 2:4][rows],
        x.new_zeros(b * z, horizon), x.new_zeros(b * z, horizon, 2), True,
    )  # fmt: skip
    return model._to_positions(actions)[:, -1].view(b, z, 2)


@torch.no_grad()
def sampled_endpoints(
    model: NHumanModel, inputs: tuple[torch.Tensor, ...], samples: int, horizon: int, gen: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """``samples`` futures per row, z ~ p(z|x) -> endpoints (B, samples, 2) and latents (B, samples)."""
    b = inputs[0].shape[0]
    sample_row = torch.arange(b).repeat_interleave(samples)
    r = sample_row.shape[0]
    u = torch.rand(r, generator=gen)
    uniform, normal = torch.rand(r, horizon, generator=gen), torch.randn(r, horizon, 2, generator=gen)
    positions, latent = model(*inputs, sample_row, u, uniform, normal)
    return positions[:, -1].view(b, samples, 2), latent.view(b, samples)


def _entropy(log_p: torch.Tensor) -> torch.Tensor:
    return -(log_p.exp() * log_p).sum(dim=-1)


@torch.no_grad()
def latent_diagnostics(
    model: NHumanModel, batches: Sequence[GraphBatch], *, samples: int = 100, max_rows: int = 256, seed: int = 0
) -> dict[str, Any]:
    """The diagnostics above on up to ``max_rows`` rows of ``batches`` (with futures)."""
    was_training = model.training
    model.eval()
    batch = GraphBatch.concat(list(batches))
    if batch.num_rows > max_rows:
        pick = np.sort(np.random.default_rng([seed, 3]).choice(batch.num_rows, max_rows, replace=False))
        batch = batch.take(pick)
    inputs = batch.network_inputs()
    b = batch.num_rows
    x = model.encode(*inputs)
    row_type = inputs[5]
    prior = model.prior_logits(x, row_type)
    log_p_vars = torch.log_softmax(prior, dim=-1)  # (B, N_K, K_z)
    log_q_vars = torch.log_softmax(model.posterior_logits(inputs, x, batch.future), dim=-1)
    kl = (log_q_vars.exp() * (log_q_vars - log_p_vars)).sum(dim=-1).mean(dim=0)  # (N_K,)
    log_p = model.joint_log_prior(prior)  # (B, Z)
    log_q = log_q_vars.flatten(1) @ model.latent_onehots.t()
    p = log_p.exp()
    marginal = p.mean(dim=0)
    mi = float(-(marginal * marginal.clamp(min=1e-12).log()).sum() - _entropy(log_p).mean())

    # Most likely future of every (row, z): p-weighted spread of the endpoints.
    horizon = batch.future.shape[1]
    ends = most_likely_endpoints(model, inputs, x, horizon)  # (B, Z, 2)
    centre = (p.unsqueeze(-1) * ends).sum(dim=1, keepdim=True)
    spread = float(((p * ((ends - centre) ** 2).sum(-1)).sum(dim=1)).mean().sqrt())

    # Sampled endpoints grouped by latent value.
    endpoints, labels = sampled_endpoints(model, inputs, samples, horizon, torch.Generator().manual_seed(seed))
    endpoints, labels = endpoints.numpy(), labels.numpy()
    shuffle = np.random.default_rng([seed, 5])
    r2 = [one_way_r2(endpoints[i], labels[i]) for i in range(b)]
    r2_chance = [one_way_r2(endpoints[i], shuffle.permutation(labels[i])) for i in range(b)]
    model.train(was_training)
    return {
        "kl_per_variable": [round(float(v), 4) for v in kl],
        "mi_p": round(mi, 4),
        "entropy_q": round(float(_entropy(log_q).mean()), 4),
        "entropy_p": round(float(_entropy(log_p).mean()), 4),
        "values_with_mass": int((marginal >= 0.01).sum()),
        "mode_spread": round(spread, 4),
        "endpoint_r2": round(float(np.mean(r2)), 4),
        "r2_chance": round(float(np.mean(r2_chance)), 4),
        "rows": b,
    }
