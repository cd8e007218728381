"""How the shipped example scenes were cut from the real data sets (run once; the JSON is committed).

    python examples/make_scenes.py /path/to/data     # the folder holding eth_ucy/ and nba/

- ``pedestrians.json``: ETH/UCY zara1 (crowds_zara01.txt), the frame of that recording
  with the most people whose last 8 positions (3.2 s at 2.5 Hz) are all known; one of
  them (the walker with the most room around it) plays the robot, with three candidate
  plans of 12 steps (straight on at its present velocity, and 30 degrees to either side).
- ``basketball.json``: NBA SportVU (Cleveland starters, validation games), 10 players
  at one time step with their last 8 positions at 5 Hz, in metres (x * 28.65, y * 15.24),
  node types by team and role (as training/data.py names them); no conditioning agent.

Only numpy is needed; nothing here is imported by the project.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
HISTORY = 8
ROLES = ("FORWARD", "FORWARD", "CENTER", "GUARD", "GUARD", "FORWARD", "FORWARD", "CENTER", "GUARD", "GUARD")
TEAMS = ("CLE",) * 5 + ("OPP",) * 5


def _round(a: np.ndarray) -> list:
    return np.round(a, 3).tolist()


def pedestrians(data: Path) -> dict:
    rows = np.loadtxt(data / "eth_ucy" / "zara1" / "test" / "crowds_zara01.txt")
    frames = (rows[:, 0] // 10).astype(int)
    tracks = {}
    for f, t, x, y in zip(frames, rows[:, 1], rows[:, 2], rows[:, 3]):
        tracks.setdefault(int(t), {})[int(f)] = (x, y)
    best = (0, 0)
    for f in np.unique(frames):
        n = sum(all(f - k in tr for k in range(HISTORY)) for tr in tracks.values())
        best = max(best, (n, int(f)))
    _, now = best
    agents = []
    for t, tr in sorted(tracks.items()):
        if all(now - k in tr for k in range(HISTORY)):
            history = np.array([tr[now - k] for k in reversed(range(HISTORY))])
            agents.append({"id": f"ped{t}", "type": "PEDESTRIAN", "history": _round(history)})
    # The robot: the walker (over 0.5 m/s) with the most room around it at the present.
    present = np.array([a["history"][-1] for a in agents])
    speed = np.array([np.linalg.norm(np.subtract(a["history"][-1], a["history"][-2])) / 0.4 for a in agents])
    room = np.sort(np.linalg.norm(present[:, None] - present[None], axis=-1), axis=1)[:, 1]
    robot = agents[int(np.argmax(np.where(speed > 0.5, room, -1.0)))]
    robot["id"] = "robot"
    track = np.array(robot["history"])
    velocity = (track[-1] - track[-2]) / 0.4
    plans = []
    for angle in (0.0, np.pi / 6, -np.pi / 6):
        c, s = np.cos(angle), np.sin(angle)
        v = np.array([c * velocity[0] - s * velocity[1], s * velocity[0] + c * velocity[1]])
        plans.append(_round(track[-1] + np.arange(1, 13)[:, None] * 0.4 * v))
    return {
        "dt": 0.4,
        "agents": agents,
        "conditioning": {"agent_id": "robot", "plans": plans},
        "horizon": 12,
        "num_samples": 20,
        "seed": 7,
    }


def basketball(data: Path) -> dict:
    nba = data / "nba" / "cle_starters_5hz"
    coords = np.load(nba / "player_coords_val__with_4_games.npy", allow_pickle=False)
    stops = np.load(nba / "example_stop_idxs_val__with_4_games.npy", allow_pickle=False)
    start = int(stops[3]) + 1
    now = start + 40
    metres = coords[now - HISTORY + 1 : now + 1] * np.array([28.65, 15.24])  # (8, 10, 2)
    agents = [
        {"id": f"{TEAMS[i].lower()}{i}", "type": f"{TEAMS[i]}_{ROLES[i]}", "history": _round(metres[:, i])}
        for i in range(10)
    ]
    return {
        "dt": 0.2,
        "agents": agents,
        "horizon": 15,
        "num_samples": 20,
        "seed": 7,
    }


def _dumps(scene: dict) -> str:
    """JSON with one agent (or plan) per line: readable, and still a plain /predict body."""
    lines = ["{", f'  "dt": {scene["dt"]},', '  "agents": [']
    lines += [f"    {json.dumps(a)}," for a in scene["agents"]]
    lines[-1] = lines[-1].rstrip(",")
    lines.append("  ],")
    if "conditioning" in scene:
        cond = scene["conditioning"]
        lines += ['  "conditioning": {', f'    "agent_id": {json.dumps(cond["agent_id"])},', '    "plans": [']
        lines += [f"      {json.dumps(p)}," for p in cond["plans"]]
        lines[-1] = lines[-1].rstrip(",")
        lines += ["    ]", "  },"]
    rest = [f"  {json.dumps(k)}: {json.dumps(scene[k])}" for k in ("horizon", "num_samples", "seed")]
    lines.append(",\n".join(rest))
    lines.append("}")
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> None:
    data = Path(argv[0])
    for name, scene in (("pedestrians", pedestrians(data)), ("basketball", basketball(data))):
        path = HERE / f"{name}.json"
        path.write_text(_dumps(scene))
        print(f"{path}: {len(scene['agents'])} agents")


if __name__ == "__main__":
    main(sys.argv[1:])
