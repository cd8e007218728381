"""Loaders: raw ETH/UCY files and NBA 5 Hz arrays to scene snapshots.

Both data sets become `Recording`s: a dense (F, N, 2) array of positions in metres
(NaN where track n is not visible at frame f), one node type per track, and a dt. A
recording then yields one `Snapshot` per usable frame: the `model.graph.Scene` the
model sees at that frame (every visible agent, its positions up to and including the
present) and the true future of every agent (NaN where unknown). Featurisation is NOT
done here: it is `model.graph.build_batch`, the same code the service runs.

Nothing here looks at positions after the present to build a scene: histories are
``positions[:t + 1]``, and velocities are the graph builder's backward differences.

ETH/UCY (``<dir>/<split>/{train,val,test}/*.txt``): tab-separated ``frame track x y``,
metres, frame ids multiples of 10 (``frame // 10``, dt 0.4 s).

NBA (``<dir>/player_coords_<part>.npy`` and ``example_stop_idxs_<part>.npy``): 10
players per step, court coordinates normalised to [0, 1]; metres are ``x * 28.65``,
``y * 15.24``; dt 0.2 s. Node types come from team and role. The data supports the
role of every index: 0 LeBron James and 1 Kevin Love (forwards), 2 Mozgov or Thompson
(center), 3 J.R. Smith and 4 Irving, Williams or Dellavedova (guards) for CLE; for the
opponents 5-6 forwards, 7 center, 8-9 guards. The ball is not modelled (as in the paper).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.graph import Agent, Conditioning, Scene

PEDESTRIAN = "PEDESTRIAN"
ETH_UCY_DT = 0.4
ETH_UCY_SPLITS = ("eth", "hotel", "univ", "zara1", "zara2")
PARTS = ("train", "val", "test")

NBA_DT = 0.2
COURT_LENGTH_M = 28.65  # 94 ft
COURT_WIDTH_M = 15.24  # 50 ft
NBA_PARTS = {"train": "train__with_5_games", "val": "val__with_4_games"}
# Role of each player index (see the module docstring and the data README).
NBA_ROLES = ("FORWARD", "FORWARD", "CENTER", "GUARD", "GUARD", "FORWARD", "FORWARD", "CENTER", "GUARD", "GUARD")
NBA_TEAMS = ("CLE",) * 5 + ("OPP",) * 5


class DataError(ValueError):
    """A data file that is missing or malformed; the message names the file."""


@dataclass(frozen=True)
class Recording:
    """One continuous recording: every track's position at every frame."""

    name: str  # where it came from, e.g. "eth/train/biwi_hotel_train.txt"
    positions: np.ndarray  # (F, N, 2) metres, NaN where the track is not visible
    types: tuple[str, ...]  # (N,) node type of each track
    track_ids: tuple[str, ...]  # (N,) track names, unique within the recording
    dt: float  # seconds between frames
    first_frame: int = 0  # frame index of positions[0] in the source file


@dataclass(frozen=True)
class Snapshot:
    """What the model sees at one frame, and what happened next."""

    scene: Scene
    future: np.ndarray  # (A, S, 2) true future positions of scene.agents, NaN where unknown
    source: str  # recording name
    frame: int  # frame index of the present in the recording


# ETH / UCY ----------------------------------------------------------------------------


def read_eth_ucy_file(path: str | Path) -> np.ndarray:
    """One raw file -> (rows, 4) float64 array [frame, track, x, y]; DataError naming it."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    rows = []
    with path.open() as f:
        for number, line in enumerate(f, start=1):
            if not line.strip():
                continue
            fields = line.split("\t") if "\t" in line else line.split()
            if len(fields) != 4:
                raise DataError(f"{path}:{number}: expected 4 tab-separated fields, got {len(fields)}")
            try:
                values = [float(v) for v in fields]
            except ValueError:
                raise DataError(f"{path}:{number}: not a number in {line.strip()!r}") from None
            if not np.isfinite(values).all():
                raise DataError(f"{path}:{number}: NaN or infinite value in {line.strip()!r}")
            if values[0] % 10 != 0:
                raise DataError(f"{path}:{number}: frame id {values[0]} is not a multiple of 10")
            rows.append(values)
    if not rows:
        raise DataError(f"{path}: the file holds no rows")
    return np.asarray(rows, dtype=np.float64)


def eth_ucy_recording(path: str | Path, name: str | None = None) -> Recording:
    """A raw ETH/UCY file as a dense recording (frame // 10, dt 0.4 s, one type)."""
    rows = read_eth_ucy_file(path)
    frames = (rows[:, 0] // 10).astype(np.int64)
    first = int(frames.min())
    frames -= first
    tracks, track_index = np.unique(rows[:, 1], return_inverse=True)
    positions = np.full((int(frames.max()) + 1, len(tracks), 2), np.nan)
    positions[frames, track_index] = rows[:, 2:4]
    ids = tuple(f"{t:g}" for t in tracks)
    return Recording(str(name or path), positions, (PEDESTRIAN,) * len(tracks), ids, ETH_UCY_DT, first)


def eth_ucy_files(data_dir: str | Path, split: str, part: str) -> list[Path]:
    """The raw files of one split's part, sorted; DataError if the folder is missing or empty."""
    if part not in PARTS:
        raise ValueError(f"part: {part!r} is not one of {PARTS}")
    folder = Path(data_dir) / split / part
    if not folder.is_dir():
        raise DataError(f"{folder}: no such folder (expected <data>/<split>/{{train,val,test}}/*.txt)")
    files = sorted(folder.glob("*.txt"))
    if not files:
        raise DataError(f"{folder}: no .txt files")
    return files


def load_eth_ucy(data_dir: str | Path, split: str, part: str) -> list[Recording]:
    """Every recording of ``<data_dir>/<split>/<part>/``."""
    return [eth_ucy_recording(p, f"{split}/{part}/{p.name}") for p in eth_ucy_files(data_dir, split, part)]


# NBA ----------------------------------------------------------------------------------


def nba_node_type(index: int, scheme: str = "team_role") -> str:
    """Node type of player ``index`` (0-9): team and role, or team only."""
    if scheme == "team":
        return NBA_TEAMS[index]
    if scheme == "team_role":
        return f"{NBA_TEAMS[index]}_{NBA_ROLES[index]}"
    raise ValueError(f"NBA node type scheme {scheme!r} is not 'team' or 'team_role'")


def nba_node_types(scheme: str = "team_role") -> tuple[str, ...]:
    """All node types of a scheme, in a fixed order (for ModelConfig.node_types)."""
    return tuple(dict.fromkeys(nba_node_type(i, scheme) for i in range(10)))


def _load_npy(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise DataError(f"{path}: not a readable .npy array ({exc})") from None


def load_nba(data_dir: str | Path, part: str, scheme: str = "team_role") -> list[Recording]:
    """The NBA arrays of ``part`` ('train' or 'val'), one recording per example, in metres."""
    if part not in NBA_PARTS:
        raise ValueError(f"part: {part!r} is not one of {tuple(NBA_PARTS)} (the test games are held back)")
    data_dir = Path(data_dir)
    coords_path = data_dir / f"player_coords_{NBA_PARTS[part]}.npy"
    stops_path = data_dir / f"example_stop_idxs_{NBA_PARTS[part]}.npy"
    coords = _load_npy(coords_path)
    stops = _load_npy(stops_path)
    if coords.ndim != 3 or coords.shape[1:] != (10, 2):
        raise DataError(f"{coords_path}: expected shape (T, 10, 2), got {coords.shape}")
    if stops.ndim != 1 or len(stops) < 2 or stops[0] != -1 or stops[-1] != len(coords) or np.any(np.diff(stops) < 1):
        raise DataError(f"{stops_path}: expected increasing [-1, ..., T={len(coords)}] example boundaries")
    metres = coords * np.array([COURT_LENGTH_M, COURT_WIDTH_M])
    types = tuple(nba_node_type(i, scheme) for i in range(10))
    ids = tuple(str(i) for i in range(10))
    out = []
    for e in range(len(stops) - 1):
        start, stop = int(stops[e]) + 1, int(stops[e + 1]) + 1
        out.append(Recording(f"nba/{part}/example{e + 1}", metres[start:stop], types, ids, NBA_DT, start))
    return out


# Snapshots ----------------------------------------------------------------------------


def _trailing_run(column: np.ndarray) -> int:
    """Length of the run of finite points ending at the last entry of column (K, 2)."""
    finite = np.isfinite(column).all(axis=-1)
    if not finite[-1]:
        return 0
    gaps = np.nonzero(~finite)[0]
    return len(finite) if len(gaps) == 0 else len(finite) - 1 - int(gaps[-1])


def snapshots(
    recording: Recording,
    *,
    history_points: int,
    horizon: int,
    min_history_points: int = 1,
    stride: int = 1,
) -> Iterator[Snapshot]:
    """Every usable frame of ``recording`` as a snapshot.

    A scene holds every agent visible at the present, with its last ``history_points``
    contiguous positions (fewer if its track started later). The future of an agent
    is NaN unless it has at least ``min_history_points`` positions AND a full
    ``horizon``; a frame with no such agent is not usable and is skipped.
    """
    pos = recording.positions
    n_frames = pos.shape[0]
    for t in range(0, n_frames - 1, stride):
        visible = np.nonzero(np.isfinite(pos[t]).all(axis=-1))[0]
        if len(visible) == 0:
            continue
        window = pos[max(0, t - history_points + 1) : t + 1]  # (<=L, N, 2), never after t
        agents, futures = [], []
        for n in visible:
            run = _trailing_run(window[:, n])
            history = window[len(window) - run :, n].copy()
            future = np.full((horizon, 2), np.nan)
            ahead = pos[t + 1 : t + 1 + horizon, n]
            future[: len(ahead)] = ahead
            if run < min_history_points or not np.isfinite(future).all():
                future[:] = np.nan
            agents.append(Agent(recording.track_ids[n], recording.types[n], history))
            futures.append(future)
        future_array = np.stack(futures)
        if not np.isfinite(future_array).all(axis=(1, 2)).any():
            continue
        yield Snapshot(Scene(tuple(agents)), future_array, recording.name, t)


def all_snapshots(recordings: Sequence[Recording], **kwargs) -> list[Snapshot]:
    return [s for r in recordings for s in snapshots(r, **kwargs)]


def with_conditioning(snapshot: Snapshot, rng: np.random.Generator) -> Snapshot:
    """The snapshot with one agent that has a full future as the conditioning agent.

    Its true future becomes its single plan; it is then no longer a modeled row (its
    future is set to NaN). Scenes with a single agent are returned unchanged.
    """
    full = np.nonzero(np.isfinite(snapshot.future).all(axis=(1, 2)))[0]
    if len(snapshot.scene.agents) < 2 or len(full) == 0:
        return snapshot
    pick = int(rng.choice(full))
    future = snapshot.future.copy()
    plan = future[pick][None].copy()  # (1, S, 2)
    future[pick] = np.nan
    if not np.isfinite(future).all(axis=(1, 2)).any():
        return snapshot  # nothing left to model
    cond = Conditioning(snapshot.scene.agents[pick].id, plan)
    return Snapshot(Scene(snapshot.scene.agents, cond), future, snapshot.source, snapshot.frame)
