"""Scene snapshots to batched tensors: the one featurisation used everywhere.

Training, evaluation and the service all call `build_batch`, so what is trained is
exactly what is served.

A snapshot holds agents (id, type, positions oldest first, the last one at the present)
and optionally a conditioning agent with one or more candidate plans. For each modeled
agent (every agent but the conditioning one) and each plan, `build_batch` makes one
*row*. Rows of all scenes go through the network in one call; they are sorted by node
type so that each type's sub-networks see one contiguous slice.

Node state per step is ``[px, py, vx, vy]`` (plus ``[ax, ay]`` with acceleration):
positions relative to the modeled node's present position, velocities by BACKWARD
differences only, so no feature at the present depends on anything after it. The first
known point of a track has velocity (and acceleration) zero.

Edges join two agents whose present positions are closer than ``edge_radius``. An edge
type is the ordered pair (modeled type, neighbour type); for each row and each
neighbour type the states of all such neighbours are summed per step (with their count,
so the network can take the mean instead).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields, replace

import numpy as np
import torch

from model.config import ModelConfig

# Positions are metres in a local frame; anything farther out is a unit or frame error.
MAX_COORDINATE = 1e6


class SceneError(ValueError):
    """A snapshot the graph builder cannot use; ``field`` names the offending input."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


@dataclass(frozen=True)
class Agent:
    """One person (or the conditioning agent) in a snapshot."""

    id: str
    type: str
    history: np.ndarray  # (L, 2) positions in metres, oldest first, last = present


@dataclass(frozen=True)
class Conditioning:
    """Candidate futures of one agent of the snapshot."""

    agent_id: str
    plans: np.ndarray  # (P, H, 2) future positions in metres, one every dt


@dataclass(frozen=True)
class Scene:
    """A snapshot: what the model sees at one prediction time."""

    agents: tuple[Agent, ...]
    conditioning: Conditioning | None = None


@dataclass
class GraphBatch:
    """Rows of one or more scenes, sorted by node type.

    B rows, T history steps, S plan/future steps, K node types, D state features.
    """

    history: torch.Tensor  # (B, T, D) modeled node's states
    history_mask: torch.Tensor  # (B, T) bool, True where the node was observed
    neighbors: torch.Tensor  # (B, K, T, D) per neighbour type: summed neighbour states
    neighbor_count: torch.Tensor  # (B, K, T) float, neighbours summed per step
    edge_mask: torch.Tensor  # (B, K) bool, the row has >= 1 neighbour of that type
    row_type: torch.Tensor  # (B,) long node type index, non-decreasing
    plan: torch.Tensor  # (B, S, D) conditioning agent's plan states (zeros if none)
    plan_mask: torch.Tensor  # (B,) bool, the node is connected to the conditioning agent
    origin: torch.Tensor  # (B, 2) the node's present position in metres (world frame)
    heading: torch.Tensor  # (B,) radians from the world's x axis to the row's (0 in the world frame)
    future: torch.Tensor | None = None  # (B, S, D) node's true future states (training)
    # Bookkeeping, not fed to the network.
    row_scene: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (B,)
    row_agent: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (B,)
    row_plan: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (B,) -1 = none
    edges: list[list[tuple[int, int]]] = field(default_factory=list)  # per scene

    @property
    def num_rows(self) -> int:
        return int(self.history.shape[0])

    def network_inputs(self) -> tuple[torch.Tensor, ...]:
        """The encoder inputs, in the order the network's methods take them."""
        return (
            self.history,
            self.history_mask,
            self.neighbors,
            self.neighbor_count,
            self.edge_mask,
            self.row_type,
            self.plan,
            self.plan_mask,
        )

    def take(self, index: np.ndarray) -> GraphBatch:
        """Rows ``index`` (must keep rows sorted by type); edges are kept as they are."""
        idx = torch.as_tensor(index, dtype=torch.long)
        values = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, torch.Tensor):
                values[f.name] = value.index_select(0, idx)
            elif isinstance(value, np.ndarray):
                values[f.name] = value[index]
        return replace(self, **values)

    def rotate(self, angle: torch.Tensor) -> GraphBatch:
        """Rotate every feature of row b by ``angle[b]`` radians about its origin (augmentation,
        and the heading frame); the row's axes, ``heading``, turn the other way."""
        c, s = torch.cos(angle).view(-1, 1), torch.sin(angle).view(-1, 1)  # (B, 1)

        def turn(pairs: torch.Tensor) -> torch.Tensor:
            px, py = pairs[..., 0], pairs[..., 1]
            return torch.stack((c * px - s * py, s * px + c * py), dim=-1)

        return replace(self._map_pairs(turn), heading=self.heading - angle.to(self.heading.dtype))

    def mirror(self, flip_x: torch.Tensor, flip_y: torch.Tensor) -> GraphBatch:
        """Mirror row b in x where ``flip_x[b]`` and in y where ``flip_y[b]`` (bool, (B,)):
        a sign change of every x (y) feature (augmentation)."""
        signs = torch.stack((1.0 - 2.0 * flip_x.float(), 1.0 - 2.0 * flip_y.float()), dim=-1)  # (B, 2)
        return self._map_pairs(lambda pairs: pairs * signs.to(pairs.dtype).unsqueeze(1))

    def _map_pairs(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> GraphBatch:
        """``fn`` on every (x, y) pair of every row's features, as (B, n, 2). Features are
        relative positions, velocities and accelerations, so a linear map of the plane
        applies to each pair and leaves edges, masks and counts unchanged."""

        def apply(x: torch.Tensor) -> torch.Tensor:
            return fn(x.reshape(x.shape[0], -1, 2)).reshape(x.shape)

        return replace(
            self,
            history=apply(self.history),
            neighbors=apply(self.neighbors),
            plan=apply(self.plan),
            future=None if self.future is None else apply(self.future),
        )

    @staticmethod
    def concat(batches: Sequence[GraphBatch]) -> GraphBatch:
        """Rows of several batches in one, re-sorted by type (stable)."""
        if not batches:
            raise ValueError("concat: no batches")
        scene_offset = 0
        parts: dict[str, list] = {f.name: [] for f in fields(GraphBatch)}
        for batch in batches:
            for f in fields(batch):
                value = getattr(batch, f.name)
                if f.name == "row_scene":
                    value = value + scene_offset
                parts[f.name].append(value)
            scene_offset += len(batch.edges)
        merged = {}
        for name, values in parts.items():
            if name == "edges":
                merged[name] = [e for v in values for e in v]
            elif name == "future":
                merged[name] = None if any(v is None for v in values) else torch.cat(values)
            elif isinstance(values[0], torch.Tensor):
                merged[name] = torch.cat(values)
            else:
                merged[name] = np.concatenate(values)
        batch = GraphBatch(**merged)
        order = np.argsort(batch.row_type.numpy(), kind="stable")
        if np.array_equal(order, np.arange(len(order))):
            return batch
        return batch.take(order)


# Validation --------------------------------------------------------------------------


def _positions(value: object, name: str, min_points: int) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SceneError(name, "must be a list of [x, y] positions") from None
    if array.ndim != 2 or array.shape[-1] != 2:
        raise SceneError(name, f"must be a list of [x, y] positions, got shape {array.shape}")
    if array.shape[0] < min_points:
        raise SceneError(name, f"needs at least {min_points} point(s), got {array.shape[0]}")
    if not np.isfinite(array).all():
        raise SceneError(name, "contains NaN or infinite coordinates")
    if np.abs(array).max(initial=0.0) > MAX_COORDINATE:
        raise SceneError(name, f"has a coordinate beyond +-{MAX_COORDINATE:g} m")
    return array


def _usable_histories(scene: Scene, config: ModelConfig) -> bool:
    """Whether every agent's id, type and history pass `validate_scene`'s checks, tested
    all at once (one finiteness and range test over all the positions); False sends the
    scene through the field-by-field checks, which name the first bad field."""
    agents = scene.agents
    if len({a.id for a in agents}) != len(agents) or any(a.type not in config.node_types for a in agents):
        return False
    try:
        arrays = [np.asarray(a.history, dtype=np.float64) for a in agents]
    except (TypeError, ValueError, OverflowError):
        return False
    if any(a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 1 for a in arrays):
        return False
    points = np.concatenate(arrays)
    return bool(np.isfinite(points).all()) and float(np.abs(points).max()) <= MAX_COORDINATE


def validate_scene(scene: Scene, config: ModelConfig, horizon: int) -> None:
    """Raise SceneError naming the first field of ``scene`` the model cannot use."""
    if scene.agents and _usable_histories(scene, config):
        _validate_conditioning(scene, horizon)
        return
    if not scene.agents:
        raise SceneError("agents", "the scene has no agents")
    seen: set[str] = set()
    for i, agent in enumerate(scene.agents):
        if agent.id in seen:
            raise SceneError(f"agents[{i}].id", f"duplicate agent id {agent.id!r}")
        seen.add(agent.id)
        if agent.type not in config.node_types:
            raise SceneError(
                f"agents[{i}].type",
                f"unknown node type {agent.type!r}; the model knows {list(config.node_types)}",
            )
        _positions(agent.history, f"agents[{i}].history", 1)
    _validate_conditioning(scene, horizon)


def _validate_conditioning(scene: Scene, horizon: int) -> None:
    cond = scene.conditioning
    if cond is None:
        return
    if all(a.id != cond.agent_id for a in scene.agents):
        raise SceneError("conditioning.agent_id", f"no agent has id {cond.agent_id!r}")
    plans = np.asarray(cond.plans, dtype=np.float64)
    if plans.ndim != 3 or plans.shape[0] < 1:
        raise SceneError("conditioning.plans", "must be a non-empty list of plans")
    for p in range(plans.shape[0]):
        name = f"conditioning.plans[{p}]"
        array = _positions(plans[p], name, 1)
        if array.shape[0] != horizon:
            raise SceneError(name, f"must hold exactly horizon={horizon} positions, got {array.shape[0]}")
    if len(scene.agents) < 2:
        raise SceneError("agents", "the only agent is the conditioning agent; nothing to predict")


# Featurisation -----------------------------------------------------------------------


def _differences(points: np.ndarray, known: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Backward differences along axis 1; zero (and unknown) where the previous is unknown.

    points (A, K, 2) with NaN where missing, known (A, K) bool -> (A, K, 2), (A, K).
    """
    diff = np.zeros_like(points)
    both = known[:, 1:] & known[:, :-1]
    step = (points[:, 1:] - points[:, :-1]) / dt
    diff[:, 1:] = np.where(both[..., None], step, 0.0)
    diff_known = np.zeros_like(known)
    diff_known[:, 1:] = both
    return diff, diff_known


def _track_states(tracks: np.ndarray, config: ModelConfig) -> tuple[np.ndarray, np.ndarray]:
    """Absolute states of padded tracks.

    tracks (A, K, 2), NaN-padded at the front -> states (A, K, D) with zeros where not
    observed, and the observed mask (A, K).
    """
    observed = np.isfinite(tracks).all(axis=-1)
    vel, vel_known = _differences(tracks, observed, config.dt)
    parts = [np.where(observed[..., None], tracks, 0.0), vel]
    if config.use_acceleration:
        acc, _ = _differences(np.where(vel_known[..., None], vel, np.nan), vel_known, config.dt)
        parts.append(acc)
    return np.concatenate(parts, axis=-1), observed


def _continue_states(start: np.ndarray, start_state: np.ndarray, path: np.ndarray, config: ModelConfig) -> np.ndarray:
    """States along a future path that starts after a known present.

    start (N, 2) present positions, start_state (N, D) present states (absolute),
    path (N, S, 2) future positions -> (N, S, D) absolute states.
    """
    points = np.concatenate([start[:, None], path], axis=1)  # (N, S+1, 2)
    vel = np.diff(points, axis=1) / config.dt  # (N, S, 2)
    parts = [path, vel]
    if config.use_acceleration:
        vels = np.concatenate([start_state[:, None, 2:4], vel], axis=1)
        parts.append(np.diff(vels, axis=1) / config.dt)
    return np.concatenate(parts, axis=-1)


def _scene_rows(
    scene: Scene,
    config: ModelConfig,
    future: np.ndarray | None,
) -> dict[str, np.ndarray]:
    t_len, dim, n_types = config.history_length, config.state_dim, config.num_node_types
    extra = 2 if config.use_acceleration else 1
    k_len = t_len + extra
    n_agents = len(scene.agents)

    tracks = np.full((n_agents, k_len, 2), np.nan)
    for i, agent in enumerate(scene.agents):
        hist = np.asarray(agent.history, dtype=np.float64)[-k_len:]
        tracks[i, k_len - len(hist) :] = hist
    states, observed = _track_states(tracks, config)
    states, observed = states[:, -t_len:], observed[:, -t_len:]  # (A, T, D), (A, T)
    present = tracks[:, -1]  # (A, 2)
    types = np.array([config.node_types.index(a.type) for a in scene.agents])

    offsets = present[:, None] - present[None]
    dist = np.sqrt((offsets * offsets).sum(axis=-1))  # np.linalg.norm's sum and root, without its overhead
    adjacent = (dist < config.edge_radius) & ~np.eye(n_agents, dtype=bool)  # (A, A)
    by_type = adjacent[:, None, :] & (types[None, None, :] == np.arange(n_types)[None, :, None])
    by_type = by_type.astype(np.float64)  # (A, K, A): neighbour j of i has type k

    counts = np.einsum("ikj,jt->ikt", by_type, observed.astype(np.float64))  # (A, K, T)
    sums = np.einsum("ikj,jtd->iktd", by_type, states)  # (A, K, T, D)
    sums[..., :2] -= counts[..., None] * present[:, None, None, :]  # relative positions
    history = states.copy()
    history[..., :2] -= present[:, None, :]
    history *= observed[..., None]
    edge_mask = by_type.any(axis=-1)

    cond = scene.conditioning
    cond_index = -1
    if cond is not None:
        cond_index = next(i for i, a in enumerate(scene.agents) if a.id == cond.agent_id)
        plans = np.asarray(cond.plans, dtype=np.float64)  # (P, H, 2)
        n_plans = plans.shape[0]
        plan_states = _continue_states(
            np.repeat(present[cond_index][None], n_plans, 0),
            np.repeat(states[cond_index, -1][None], n_plans, 0),
            plans,
            config,
        )  # (P, H, D)
    modeled = [i for i in range(n_agents) if i != cond_index]
    if future is not None:
        modeled = [i for i in modeled if np.isfinite(future[i]).all()]
    plan_ids = list(range(n_plans)) if cond is not None else [-1]
    rows = np.array([(i, p) for i in modeled for p in plan_ids], dtype=np.int64).reshape(-1, 2)
    agent_idx, plan_idx = rows[:, 0], rows[:, 1]

    if cond is not None:
        plan = plan_states[plan_idx].copy()  # (B, H, D)
        plan[..., :2] -= present[agent_idx][:, None, :]
        plan_mask = adjacent[agent_idx, cond_index]
        plan = plan * plan_mask[:, None, None]
    else:
        plan = np.zeros((len(rows), 0, dim))
        plan_mask = np.zeros(len(rows), dtype=bool)

    out = {
        "history": history[agent_idx],
        "history_mask": observed[agent_idx],
        "neighbors": sums[agent_idx],
        "neighbor_count": counts[agent_idx],
        "edge_mask": edge_mask[agent_idx],
        "row_type": types[agent_idx],
        "plan": plan,
        "plan_mask": plan_mask,
        "origin": present[agent_idx],
        "row_agent": agent_idx,
        "row_plan": plan_idx,
    }
    if future is not None:
        fut = _continue_states(present[agent_idx], states[agent_idx, -1], future[agent_idx], config)
        fut[..., :2] -= present[agent_idx][:, None, :]
        out["future"] = fut
    iu, ju = np.nonzero(adjacent)
    upper = iu < ju
    out["edges"] = list(zip(iu[upper].tolist(), ju[upper].tolist(), strict=True))
    return out


def build_batch(
    scenes: Sequence[Scene],
    config: ModelConfig,
    *,
    horizon: int | None = None,
    futures: Sequence[np.ndarray] | None = None,
    validate: bool = True,
) -> GraphBatch:
    """Featurise ``scenes`` into one batch of rows sorted by node type.

    ``horizon`` is the length every plan must have (default: the model's). With
    ``futures`` (training and evaluation), scene s gets ``futures[s]`` of shape
    (A, S, 2), the true future positions of its agents, NaN where unknown; only agents
    with a full future become rows, and the batch carries their future states.
    """
    horizon = config.horizon if horizon is None else horizon
    if futures is not None and len(futures) != len(scenes):
        raise ValueError("futures: one array per scene is needed")
    per_scene = []
    for s, scene in enumerate(scenes):
        if validate:
            validate_scene(scene, config, horizon)
        fut = None if futures is None else np.asarray(futures[s], dtype=np.float64)
        rows = _scene_rows(scene, config, fut)
        rows["row_scene"] = np.full(len(rows["row_agent"]), s, dtype=np.int64)
        per_scene.append(rows)

    def cat(name: str) -> np.ndarray:
        if len(per_scene) == 1:
            return per_scene[0][name]
        return np.concatenate([r[name] for r in per_scene], axis=0)

    # Every row has a plan of `horizon` steps (zeros, masked off, without conditioning), so
    # batches of one horizon always concatenate.
    plans = [
        r["plan"] if r["plan"].shape[1] == horizon else np.zeros((len(r["row_agent"]), horizon, config.state_dim))
        for r in per_scene
    ]
    row_type = cat("row_type")
    # Rows already sorted by type (one type, or scenes in type order) need no reordering copy.
    order = None if bool(np.all(row_type[1:] >= row_type[:-1])) else np.argsort(row_type, kind="stable")

    def sort(array: np.ndarray) -> np.ndarray:
        return array if order is None else array[order]

    def tensor(array: np.ndarray, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        # float64 -> float32 in numpy (the same rounding as torch's, without a torch call per array).
        array = sort(array)
        array = array.astype(np.float32, order="C") if dtype == torch.float32 else np.ascontiguousarray(array)
        return torch.from_numpy(array).to(dtype)

    has_future = futures is not None
    batch = GraphBatch(
        history=tensor(cat("history")),
        history_mask=tensor(cat("history_mask"), torch.bool),
        neighbors=tensor(cat("neighbors")),
        neighbor_count=tensor(cat("neighbor_count")),
        edge_mask=tensor(cat("edge_mask"), torch.bool),
        row_type=tensor(row_type, torch.long),
        plan=tensor(np.concatenate(plans, axis=0)),
        plan_mask=tensor(cat("plan_mask"), torch.bool),
        origin=tensor(cat("origin")),
        heading=torch.zeros(len(row_type)),
        future=tensor(cat("future")) if has_future else None,
        row_scene=sort(cat("row_scene")),
        row_agent=sort(cat("row_agent")),
        row_plan=sort(cat("row_plan")),
        edges=[r["edges"] for r in per_scene],
    )
    if config.frame == "heading":  # each row turned so that its present velocity points along +x
        velocity = batch.history[:, -1, 2:4]
        batch = batch.rotate(-torch.atan2(velocity[:, 1], velocity[:, 0]))
    return batch


def feature_scale(config: ModelConfig, position: float, velocity: float, acceleration: float) -> torch.Tensor:
    """A (D,) scale vector for node states: isotropic, so rotations commute with it."""
    values = [position, position, velocity, velocity]
    if config.use_acceleration:
        values += [acceleration, acceleration]
    if not all(math.isfinite(v) and v > 0 for v in values):
        raise ValueError(f"feature scale: must be positive and finite, got {values}")
    return torch.tensor(values, dtype=torch.float32)
