"""Every training choice in one frozen dataclass (the model's choices are `ModelConfig`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

Dataset = Literal["eth_ucy", "nba"]


@dataclass(frozen=True)
class TrainConfig:
    # Which loader reads --data: "eth_ucy" (raw pedestrian files) or "nba" (5 Hz arrays).
    dataset: Dataset = "eth_ucy"
    # ETH/UCY leave-one-scene-out split (eth, hotel, univ, zara1, zara2); ignored for NBA.
    split: str = "eth"
    # NBA node types: "team_role" (CLE/OPP x forward/center/guard, 6 types) or "team" (2).
    nba_types: str = "team_role"
    # Seed of every random choice: initialisation, shuffling, conditioning, rotations.
    seed: int = 0
    # Adam learning rate.
    learning_rate: float = 2e-3
    # Multiplicative learning-rate decay applied after every optimiser step.
    lr_decay: float = 0.9999
    # Global gradient-norm clip.
    grad_clip: float = 1.0
    # Target number of modeled rows per optimiser step (whole snapshots are kept together).
    batch_rows: int = 256
    # Upper bound on epochs (passes over the training snapshots).
    max_epochs: int = 100
    # Stop after this many optimiser steps in one epoch (0: the whole epoch); shortens epochs.
    max_steps_per_epoch: int = 0
    # Stop after this many optimiser steps in total (0: no limit); makes a time-boxed run reproducible.
    max_steps: int = 0
    # Wall-clock budget in minutes for the whole run (0: none); checked after every step.
    max_minutes: float = 0.0
    # Early stopping: epochs without a better validation NLL before training stops.
    patience: int = 5
    # KL weight at step 0 (KL annealing).
    kl_start: float = 0.0
    # Optimiser steps over which the KL weight rises linearly from kl_start to 1.
    kl_anneal_steps: int = 500
    # Fraction of training snapshots given a conditioning agent (its true future as the plan),
    # so the Future Conditional Encoder is trained; evaluation uses none.
    conditioning_fraction: float = 0.5
    # Rotate every row by a uniform random angle each step (pedestrians; not for NBA courts).
    rotation_augmentation: bool = True
    # Rows need at least this many history positions (present included) to be trained on.
    min_history_points: int = 2
    # Use every k-th frame of the recordings as a prediction time (1: every frame).
    frame_stride: int = 1
    # Cap on validation rows per evaluation of the validation NLL (0: all); a fixed subset.
    max_val_rows: int = 4000
    # Torch intra-op threads per process (the machine is shared; keep 1).
    threads: int = 1

    def __post_init__(self) -> None:
        if self.dataset not in ("eth_ucy", "nba"):
            raise ValueError(f"dataset: {self.dataset!r} is not 'eth_ucy' or 'nba'")
        if not 0.0 <= self.conditioning_fraction <= 1.0:
            raise ValueError(f"conditioning_fraction: must be in [0, 1], got {self.conditioning_fraction}")
        for name in ("batch_rows", "max_epochs", "min_history_points", "frame_stride", "threads"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be at least 1, got {getattr(self, name)}")
        if self.learning_rate <= 0 or self.grad_clip <= 0:
            raise ValueError("learning_rate and grad_clip must be positive")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)
