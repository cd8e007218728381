"""Every model choice in one frozen dataclass.

Defaults are the paper's (Ivanovic et al., "Generative Modeling of Multimodal
Multi-Human Behavior", section "N human modeling"). Every ablation the paper runs
(N_K, K_z, N_GMM, edge radius, edge combination, edge influence encoder) is a field
here, so a variant is a different config, never a code change.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

EdgeCombine = Literal["sum", "mean"]
EdgeInfluence = Literal["bilstm", "sum", "max"]
MostLikelyLatent = Literal["expected", "argmax"]
Frame = Literal["world", "heading"]

_EDGE_COMBINE = ("sum", "mean")
_EDGE_INFLUENCE = ("bilstm", "sum", "max")
_MOST_LIKELY_LATENT = ("expected", "argmax")
_FRAMES = ("world", "heading")


@dataclass(frozen=True)
class ModelConfig:
    # Names of the node types, in a fixed order; a node type's index is its position here.
    node_types: tuple[str, ...] = ("PEDESTRIAN",)
    # Seconds between two consecutive positions, in histories and in predictions.
    dt: float = 0.4
    # Positions the model reads per node, the present one included (8 = 3.2 s at 2.5 Hz).
    history_length: int = 8
    # Default number of future steps predicted (12 = 4.8 s at 2.5 Hz).
    horizon: int = 12
    # Two nodes closer than this many metres at the present are joined by an edge.
    edge_radius: float = 3.0
    # How the states of a node's neighbours of one edge type are combined: the paper
    # measures "sum" better than "mean".
    edge_combine: EdgeCombine = "sum"
    # How the encoded edge types are merged: bidirectional LSTM (paper), or element-wise
    # sum or max over the present edge types.
    edge_influence: EdgeInfluence = "bilstm"
    # Number of categorical latent variables (N_K).
    latent_variables: int = 2
    # Values each latent variable takes (K_z); the joint latent has K_z ** N_K values.
    latent_values: int = 5
    # Components of the Gaussian mixture over each step's action (N_GMM).
    mixture_components: int = 16
    # Hidden size of each Edge Encoder LSTM (one per edge type).
    edge_hidden: int = 8
    # Hidden size of each direction of the Edge Influence Encoder bi-LSTM.
    edge_influence_hidden: int = 8
    # Hidden size of the Node History Encoder LSTM.
    history_hidden: int = 32
    # Hidden size of each direction of the Future Conditional Encoder bi-LSTM (shared).
    plan_hidden: int = 32
    # Hidden size of each direction of the Node Future Encoder bi-LSTM (training only).
    future_hidden: int = 32
    # Hidden size of the hidden layer of the p(z|x) and q(z|x,y) networks.
    latent_mlp_hidden: int = 32
    # Hidden size of the decoder LSTM.
    decoder_hidden: int = 128
    # Speed cap in m/s applied to every predicted action (Usain Bolt's record).
    max_speed: float = 12.42
    # Add acceleration (backward difference of velocity) to each node state.
    use_acceleration: bool = False
    # Lower bound of the mixture's log standard deviations (in log m/s).
    log_sigma_min: float = -5.0
    # Upper bound of the mixture's log standard deviations (in log m/s).
    log_sigma_max: float = 3.0
    # The deterministic `most_likely` future: each latent value's mode future (the most
    # probable component's mean at each step) averaged with the weights p(z|x)
    # ("expected"), or the mode future of the single most probable value ("argmax", the
    # paper's). With the modes carried by z, p(z|x) is flat and argmax z an arbitrary pick.
    most_likely_latent: MostLikelyLatent = "expected"
    # The axes of each row's features (positions are relative to its node's present either
    # way): the world's ("world", the paper's), or turned so that the node's present velocity
    # points along +x ("heading"; beyond the paper: exact rotation invariance, no augmentation).
    frame: Frame = "world"

    def __post_init__(self) -> None:
        if not self.node_types:
            raise ValueError("node_types: at least one node type is needed")
        if len(set(self.node_types)) != len(self.node_types):
            raise ValueError(f"node_types: duplicate names in {self.node_types}")
        if self.edge_combine not in _EDGE_COMBINE:
            raise ValueError(f"edge_combine: {self.edge_combine!r} is not one of {_EDGE_COMBINE}")
        if self.edge_influence not in _EDGE_INFLUENCE:
            raise ValueError(f"edge_influence: {self.edge_influence!r} is not one of {_EDGE_INFLUENCE}")
        if self.most_likely_latent not in _MOST_LIKELY_LATENT:
            raise ValueError(f"most_likely_latent: {self.most_likely_latent!r} is not one of {_MOST_LIKELY_LATENT}")
        if self.frame not in _FRAMES:
            raise ValueError(f"frame: {self.frame!r} is not one of {_FRAMES}")
        if not isinstance(self.use_acceleration, bool):
            raise ValueError(f"use_acceleration: must be true or false, got {self.use_acceleration!r}")
        for name in (
            "history_length",
            "horizon",
            "latent_variables",
            "latent_values",
            "mixture_components",
            "edge_hidden",
            "edge_influence_hidden",
            "history_hidden",
            "plan_hidden",
            "future_hidden",
            "latent_mlp_hidden",
            "decoder_hidden",
        ):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be at least 1, got {getattr(self, name)}")
        for name in ("dt", "edge_radius", "max_speed"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"{name}: must be positive, got {getattr(self, name)}")

    # Derived sizes -----------------------------------------------------------------

    @property
    def num_node_types(self) -> int:
        return len(self.node_types)

    @property
    def edge_types(self) -> tuple[tuple[str, str], ...]:
        """Ordered pairs (modeled node type, neighbour type), modeled type major."""
        return tuple((a, b) for a in self.node_types for b in self.node_types)

    @property
    def state_dim(self) -> int:
        """Features per node and step: position and velocity, plus acceleration."""
        return 6 if self.use_acceleration else 4

    @property
    def num_latents(self) -> int:
        """Number of joint latent values, K_z ** N_K."""
        return self.latent_values**self.latent_variables

    @property
    def most_likely_rows(self) -> int:
        """Decoder rows a `most_likely` future takes per person and plan."""
        return self.num_latents if self.most_likely_latent == "expected" else 1

    @property
    def edge_influence_dim(self) -> int:
        if self.edge_influence == "bilstm":
            return 4 * self.edge_influence_hidden  # forward and backward h and c
        return self.edge_hidden

    @property
    def encoding_dim(self) -> int:
        """Size of x: history encoding, edge influence, plan encoding."""
        return self.history_hidden + self.edge_influence_dim + 2 * self.plan_hidden

    # Serialisation -----------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["node_types"] = list(self.node_types)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"model config: unknown fields {unknown}")
        values = dict(data)
        if "node_types" in values:
            values["node_types"] = tuple(values["node_types"])
        return cls(**values)

    def replace(self, **changes: Any) -> ModelConfig:
        return dataclasses.replace(self, **changes)
