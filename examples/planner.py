"""A worked planner: each tick, ask nhuman how people would react to K candidate robot plans, pick the safest.

    nhuman serve &                                  # or any running service
    python examples/planner.py --url http://127.0.0.1:8000 --ticks 5 --candidates 7

The scene is ``examples/pedestrians.json`` (real ETH/UCY people; "robot" is one of them,
given a goal 6 m ahead). Every tick the planner:

1. makes K straight candidate plans for the robot: a fan of headings around the
   direction to the goal, at walking speed, ``horizon`` steps of ``dt``;
2. sends the snapshot with ALL K plans in ONE request, so the service predicts every
   person's futures conditioned on each plan (a person may yield to one plan, not another);
3. scores each plan over the sampled futures: the collision probability (share of
   samples in which some person comes within ``--radius`` of the robot at the same time
   step) and the clearance (the 10th percentile, over samples, of the closest approach);
4. keeps the plan with the lowest collision probability, then the largest clearance,
   then the most progress to the goal; prints it and why;
5. moves the robot one step along it and the people one step at their present velocity
   (a stand-in for the next perception frame), and starts again.

Only the client package is used: a planner needs nothing of the model or the service.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clients import Agent, Client, NhumanError, Prediction, Snapshot

SCENE = Path(__file__).resolve().parent / "pedestrians.json"


@dataclass(frozen=True)
class PlanScore:
    index: int
    heading_deg: float  # relative to the direction of the goal
    collision_probability: float  # share of samples where someone comes within the radius
    clearance_m: float  # 10th percentile over samples of the closest approach (metres)
    progress_m: float  # how much closer to the goal the plan ends (metres)
    closest_agent: str  # who comes closest in the worst sample


def candidate_plans(
    position: np.ndarray, goal: np.ndarray, *, k: int, speed: float, horizon: int, dt: float, spread_deg: float = 90.0
) -> tuple[np.ndarray, np.ndarray]:
    """K straight plans (K, horizon, 2) fanned over ``spread_deg`` around the goal direction, and their headings."""
    direction = np.arctan2(*(goal - position)[::-1])
    offsets = np.radians(np.linspace(-spread_deg / 2, spread_deg / 2, k)) if k > 1 else np.zeros(1)
    steps = np.arange(1, horizon + 1)[:, None] * dt * speed  # (H, 1)
    plans = [position + steps * np.array([np.cos(direction + o), np.sin(direction + o)]) for o in offsets]
    return np.stack(plans), np.degrees(offsets)


def score_plans(
    prediction: Prediction, plans: np.ndarray, headings: np.ndarray, goal: np.ndarray, start: np.ndarray, radius: float
) -> list[PlanScore]:
    scores = []
    for k, plan in enumerate(plans):
        by_agent = prediction.for_plan(k)
        ids = list(by_agent)
        samples = np.stack([by_agent[i].samples for i in ids])  # (A, S, H, 2)
        gaps = np.linalg.norm(samples - plan[None, None], axis=-1)  # (A, S, H) same-time distances
        closest = gaps.min(axis=(0, 2))  # (S,) closest approach in each sample
        worst = np.unravel_index(np.argmin(gaps), gaps.shape)
        scores.append(
            PlanScore(
                index=k,
                heading_deg=float(headings[k]),
                collision_probability=float((closest < radius).mean()),
                clearance_m=float(np.percentile(closest, 10)),
                progress_m=float(np.linalg.norm(goal - start) - np.linalg.norm(goal - plan[-1])),
                closest_agent=ids[worst[0]],
            )
        )
    return scores


def choose(scores: Sequence[PlanScore]) -> PlanScore:
    """Lowest collision probability, then largest clearance, then most progress."""
    return min(scores, key=lambda s: (s.collision_probability, -round(s.clearance_m, 2), -s.progress_m))


def explain(best: PlanScore, scores: Sequence[PlanScore], radius: float) -> str:
    others = [s for s in scores if s.index != best.index]
    runner = choose(others) if others else None
    why = (
        f"plan {best.index} (heading {best.heading_deg:+.0f} deg from the goal): "
        f"collision probability {best.collision_probability:.0%} (someone within {radius:g} m), "
        f"clearance {best.clearance_m:.2f} m (10th percentile of the closest approach, nearest: {best.closest_agent}), "
        f"progress {best.progress_m:.2f} m"
    )
    if runner is not None:
        why += (
            f"; next best plan {runner.index} ({runner.heading_deg:+.0f} deg): "
            f"{runner.collision_probability:.0%}, {runner.clearance_m:.2f} m"
        )
    return why


def step_world(snapshot: Snapshot, robot_next: np.ndarray) -> Snapshot:
    """One dt later: the robot took the first step of its plan, everyone else kept their velocity."""
    agents = []
    for a in snapshot.agents:
        nxt = robot_next if a.id == snapshot.conditioning_agent else a.history[-1] + (a.history[-1] - a.history[-2])
        agents.append(Agent(a.id, a.type, np.vstack([a.history[1:], nxt])))
    return snapshot.replace(agents=agents)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="the service's HTTP base URL")
    parser.add_argument("--scene", type=Path, default=SCENE, help="a /predict JSON body with a 'robot' agent")
    parser.add_argument("--ticks", type=int, default=3)
    parser.add_argument("--candidates", type=int, default=7, help="K plans per request")
    parser.add_argument("--samples", type=int, default=20, help="sampled futures per person and plan")
    parser.add_argument("--speed", type=float, default=1.2, help="robot speed, m/s")
    parser.add_argument("--radius", type=float, default=0.6, help="a person closer than this (m) is a collision")
    parser.add_argument("--goal-distance", type=float, default=6.0, help="the goal is this far ahead (m)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    snapshot = Snapshot.from_json(json.loads(args.scene.read_text()))
    robot_id = snapshot.conditioning_agent or "robot"
    snapshot = snapshot.replace(conditioning_agent=robot_id, plans=(), num_samples=args.samples)
    robot = next(a for a in snapshot.agents if a.id == robot_id)
    heading = robot.history[-1] - robot.history[-2]
    goal = robot.history[-1] + args.goal_distance * heading / max(np.linalg.norm(heading), 1e-6)

    with Client(args.url, timeout=10.0) as client:
        model = client.model()
        horizon, dt = model.horizon, model.dt
        print(f"planner: model {model.name} {model.version}, {len(snapshot.agents) - 1} people, goal {goal.round(2)}")
        for tick in range(args.ticks):
            position = next(a for a in snapshot.agents if a.id == robot_id).history[-1]
            plans, headings = candidate_plans(
                position, goal, k=args.candidates, speed=args.speed, horizon=horizon, dt=dt
            )
            request = snapshot.replace(plans=list(plans), horizon=horizon, seed=args.seed + tick)
            try:
                prediction = client.predict(request)
            except NhumanError as exc:
                print(f"tick {tick}: no prediction ({exc.message}); stopping", file=sys.stderr)
                return 1
            scores = score_plans(prediction, plans, headings, goal, position, args.radius)
            best = choose(scores)
            print(f"tick {tick}: {len(plans)} plans in one request, {prediction.timing.total_ms:.0f} ms on the server")
            print(f"  chose {explain(best, scores, args.radius)}")
            snapshot = step_world(snapshot, plans[best.index][0])
    return 0


if __name__ == "__main__":
    sys.exit(main())
