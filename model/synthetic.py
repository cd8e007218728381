"""Synthetic scenes of walkers around a conditioning robot, for benchmarks and demos.

Density does not change with the number of agents (the area grows with it), so the
number of edges grows linearly with the number of nodes, as in a real crowd.
"""

from __future__ import annotations

import numpy as np

from model.graph import Agent, Conditioning, Scene


def walker(
    agent_id: str,
    start: tuple[float, float],
    velocity: tuple[float, float],
    steps: int = 8,
    kind: str = "PEDESTRIAN",
    dt: float = 0.4,
) -> Agent:
    """An agent walking in a straight line; the last of ``steps`` points is the present."""
    t = np.arange(steps, dtype=np.float64)[:, None] * dt
    return Agent(agent_id, kind, np.asarray(start) + t * np.asarray(velocity))


def plan_from(agent: Agent, velocity: tuple[float, float], horizon: int = 12, dt: float = 0.4) -> np.ndarray:
    """A straight plan at constant ``velocity`` from the agent's present: (horizon, 2)."""
    t = np.arange(1, horizon + 1, dtype=np.float64)[:, None] * dt
    return agent.history[-1] + t * np.asarray(velocity)


def crowd(
    n: int,
    seed: int = 0,
    spacing: float = 2.0,
    plans: int = 1,
    kinds: tuple[str, ...] = ("PEDESTRIAN",),
    horizon: int = 12,
) -> Scene:
    """``n`` walkers plus a conditioning agent "robot" in the middle with ``plans`` plans."""
    rng = np.random.default_rng(seed)
    side = spacing * np.sqrt(n + 1)
    agents = []
    for i in range(n):
        start = rng.uniform(0, side, 2)
        velocity = rng.normal(0, 0.7, 2)
        agents.append(walker(f"p{i}", tuple(start), tuple(velocity), kind=kinds[i % len(kinds)]))
    robot = walker("robot", (side / 2, side / 2), (0.5, 0.0), kind=kinds[0])
    agents.append(robot)
    angles = np.linspace(0, np.pi, plans)
    options = [plan_from(robot, (0.8 * np.cos(a), 0.8 * np.sin(a)), horizon) for a in angles]
    return Scene(tuple(agents), Conditioning("robot", np.stack(options)))
