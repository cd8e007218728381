"""The shipped examples: the scenes are valid /predict bodies, and the planner runs against a real server."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from clients import Client, Snapshot
from service.settings import Settings
from service.testing import RunningServer, running_server

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"


def test_pedestrian_scene_is_real_eth_ucy_motion_with_three_robot_plans() -> None:
    scene = Snapshot.from_json(json.loads((EXAMPLES / "pedestrians.json").read_text()))
    assert scene.dt == 0.4 and scene.conditioning_agent == "robot" and len(scene.plans) == 3
    assert len(scene.agents) >= 8 and all(a.history.shape == (8, 2) for a in scene.agents)
    speeds = np.concatenate([np.linalg.norm(np.diff(a.history, axis=0), axis=1) / 0.4 for a in scene.agents])
    assert 0.1 < np.median(speeds) < 2.5  # walking pace, m/s
    assert all(p.shape == (scene.horizon, 2) for p in scene.plans)


def test_basketball_scene_has_ten_players_on_the_court_in_metres_at_5_hz() -> None:
    scene = Snapshot.from_json(json.loads((EXAMPLES / "basketball.json").read_text()))
    assert scene.dt == 0.2 and len(scene.agents) == 10 and scene.conditioning_agent is None
    points = np.concatenate([a.history for a in scene.agents])
    assert points[:, 0].min() > -3 and points[:, 0].max() < 31 and points[:, 1].min() > -3 and points[:, 1].max() < 18
    assert {a.type.split("_")[0] for a in scene.agents} == {"CLE", "OPP"}


def test_pedestrian_scene_is_accepted_by_the_service_as_is(server: RunningServer) -> None:
    body = json.loads((EXAMPLES / "pedestrians.json").read_text())
    body["num_samples"] = 2
    with Client(server.http_url) as client:
        prediction = client.predict(body)
    assert prediction.plan_indices == [0, 1, 2] and len(prediction.predictions) == 3 * (len(body["agents"]) - 1)


def test_basketball_scene_is_accepted_by_a_model_with_the_nba_node_types(tmp_path: Path) -> None:
    """No trained NBA model ships yet: a random-weight one with training's NBA types, dt and horizon stands in."""
    import torch

    from model.config import ModelConfig
    from model.export import export
    from model.network import NHumanModel
    from training.data import NBA_DT, nba_node_types

    torch.manual_seed(0)
    config = ModelConfig(node_types=nba_node_types(), dt=NBA_DT, horizon=15)
    export(NHumanModel(config), tmp_path / "nba.pt", name="nba-test", version="0")
    settings = Settings(host="127.0.0.1", http_port=0, grpc_port=0, model=tmp_path / "nba.pt", warmup=False)
    body = json.loads((EXAMPLES / "basketball.json").read_text())
    with running_server(settings) as srv, Client(srv.http_url) as client:
        prediction = client.predict(body)
    assert len(prediction.predictions) == 10 and prediction.predictions[0].samples.shape == (20, 15, 2)
    assert set(prediction.model.node_types) == {a["type"] for a in body["agents"]}


def test_planner_sends_k_plans_per_tick_and_explains_its_choice(server: RunningServer) -> None:
    args = ["--url", server.http_url, "--ticks", "2", "--candidates", "4", "--samples", "4"]
    run = subprocess.run(
        [sys.executable, str(EXAMPLES / "planner.py"), *args], capture_output=True, text=True, timeout=60, cwd=ROOT
    )
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    assert lines[0].startswith("planner: model test 0")
    assert [line.split(":")[0] for line in lines if line.startswith("tick")] == ["tick 0", "tick 1"]
    chosen = [line for line in lines if line.strip().startswith("chose plan")]
    assert len(chosen) == 2 and all("collision probability" in c and "clearance" in c for c in chosen)


def test_planner_picks_the_plan_with_the_lowest_collision_probability_then_the_largest_clearance() -> None:
    sys.path.insert(0, str(EXAMPLES))
    try:
        import planner
    finally:
        sys.path.remove(str(EXAMPLES))
    s = planner.PlanScore
    scores = [s(0, 0, 0.5, 2.0, 3, "a"), s(1, 10, 0.1, 0.4, 1, "b"), s(2, -10, 0.1, 0.9, 0.5, "c")]
    assert planner.choose(scores).index == 2
    plans, headings = planner.candidate_plans(np.zeros(2), np.array([1.0, 0.0]), k=3, speed=1.0, horizon=5, dt=0.4)
    assert plans.shape == (3, 5, 2) and headings.tolist() == [-45.0, 0.0, 45.0]
    np.testing.assert_allclose(plans[1, -1], [2.0, 0.0])
