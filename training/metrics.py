"""Displacement metrics and the two baselines, on plain numpy arrays (metres).

ADE: mean over the S predicted steps of the Euclidean error; FDE: the error at the last
step. Best-of-N takes, per agent, the minimum over the N samples of each metric
separately (the field's convention: min ADE and min FDE may come from different samples).
"""

from __future__ import annotations

import numpy as np


def displacement_errors(samples: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """samples (N, S, 2), truth (S, 2) -> ADE (N,), FDE (N,) in metres."""
    dist = np.linalg.norm(np.asarray(samples, np.float64) - np.asarray(truth, np.float64)[None], axis=-1)  # (N, S)
    return dist.mean(axis=-1), dist[:, -1]


def best_of_n(samples: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Minimum ADE and minimum FDE over the samples (N, S, 2)."""
    ade, fde = displacement_errors(samples, truth)
    return float(ade.min()), float(fde.min())


def constant_velocity(history: np.ndarray, horizon: int) -> np.ndarray:
    """Extrapolate the last step (backward difference) of history (L >= 1, 2) -> (S, 2)."""
    history = np.asarray(history, np.float64)
    step = history[-1] - history[-2] if len(history) >= 2 else np.zeros(2)
    k = np.arange(1, horizon + 1, dtype=np.float64)[:, None]
    return history[-1] + k * step


def linear_fit(history: np.ndarray, horizon: int) -> np.ndarray:
    """Least-squares straight line through history (L, 2) against time, extrapolated -> (S, 2)."""
    history = np.asarray(history, np.float64)
    if len(history) < 2:
        return np.repeat(history[-1:], horizon, axis=0)
    t = np.arange(-(len(history) - 1), 1, dtype=np.float64)  # present at t = 0
    design = np.stack([np.ones_like(t), t], axis=1)  # (L, 2)
    coef, *_ = np.linalg.lstsq(design, history, rcond=None)  # (2, 2)
    future_t = np.arange(1, horizon + 1, dtype=np.float64)
    return coef[0] + future_t[:, None] * coef[1]
