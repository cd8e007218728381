"""Property tests: random scenes never crash graph building and keep its invariances."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from model.config import ModelConfig
from model.graph import MAX_COORDINATE, Agent, Conditioning, Scene, SceneError, build_batch

CFG = ModelConfig(node_types=("PEDESTRIAN", "BIKE"))
coordinate = st.floats(-MAX_COORDINATE, MAX_COORDINATE, allow_nan=False, allow_infinity=False)
local = st.floats(-20.0, 20.0, allow_nan=False, allow_infinity=False)


@st.composite
def scenes(draw, coords=local):
    n = draw(st.integers(1, 8))
    agents = []
    for i in range(n):
        length = draw(st.integers(1, 12))
        points = draw(st.lists(st.tuples(coords, coords), min_size=length, max_size=length))
        agents.append(Agent(f"a{i}", draw(st.sampled_from(CFG.node_types)), np.array(points, dtype=np.float64)))
    conditioning = None
    if n > 1 and draw(st.booleans()):
        plans = draw(st.integers(1, 3))
        start = agents[-1].history[-1]
        steps = draw(st.lists(st.tuples(local, local), min_size=plans * 12, max_size=plans * 12))
        plan = start + np.cumsum(np.array(steps).reshape(plans, 12, 2) * 0.1, axis=1)
        conditioning = Conditioning(agents[-1].id, plan)
    return Scene(tuple(agents), conditioning)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenes(coords=coordinate))
def test_graph_building_never_crashes_and_gives_finite_features(scene):
    try:
        batch = build_batch([scene], CFG)
    except SceneError as error:  # only a clear, named refusal is allowed
        assert error.field.startswith(("agents", "conditioning"))
        return
    for name in ("history", "neighbors", "neighbor_count", "plan", "origin"):
        assert torch.isfinite(getattr(batch, name)).all(), name
    modeled = len(scene.agents) - (scene.conditioning is not None)
    plans = 1 if scene.conditioning is None else len(scene.conditioning.plans)
    assert batch.num_rows == modeled * plans


@settings(max_examples=100, deadline=None)
@given(scenes(), st.randoms(use_true_random=False))
def test_reordering_agents_permutes_rows_and_nothing_else(scene, rnd):
    order = list(range(len(scene.agents)))
    rnd.shuffle(order)
    shuffled = Scene(tuple(scene.agents[i] for i in order), scene.conditioning)
    a, b = build_batch([scene], CFG), build_batch([shuffled], CFG)

    def keyed(batch, agents):
        return {(agents[int(r)].id, int(p)): i for i, (r, p) in enumerate(zip(batch.row_agent, batch.row_plan))}

    ka, kb = keyed(a, scene.agents), keyed(b, shuffled.agents)
    assert ka.keys() == kb.keys()
    for key, i in ka.items():
        j = kb[key]
        for name in ("history", "history_mask", "edge_mask", "plan", "plan_mask", "neighbor_count"):
            assert torch.equal(getattr(a, name)[i], getattr(b, name)[j]), name
        assert torch.allclose(a.neighbors[i], b.neighbors[j], atol=1e-4)
    ids_a = {frozenset((scene.agents[i].id, scene.agents[j].id)) for i, j in a.edges[0]}
    ids_b = {frozenset((shuffled.agents[i].id, shuffled.agents[j].id)) for i, j in b.edges[0]}
    assert ids_a == ids_b


def test_a_coordinate_beyond_the_bound_is_refused_by_name():
    scene = Scene((Agent("a", "PEDESTRIAN", np.array([[0.0, 2 * MAX_COORDINATE]])),))
    with pytest.raises(SceneError, match="beyond") as info:
        build_batch([scene], CFG)
    assert info.value.field == "agents[0].history"


# Hostile scenes: anything a request can carry is refused by name or featurised finitely ----------

hostile_number = st.one_of(
    coordinate,
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([MAX_COORDINATE, -MAX_COORDINATE, np.nextafter(MAX_COORDINATE, np.inf), 5e-324, -0.0]),
)


@st.composite
def hostile_scenes(draw):
    """Scenes as a request could send them: any ids (empty, duplicate), any types, empty or
    long histories, non-finite or out-of-bound numbers, a conditioning agent that may not
    exist with plans of any length (or none)."""
    n = draw(st.integers(0, 6))
    ids = st.sampled_from(["a", "b", "c", "", "robot"])
    types = st.sampled_from([*CFG.node_types, "", "CAR"])
    agents = []
    for i in range(n):
        length = draw(st.integers(0, 14))
        points = draw(st.lists(st.tuples(hostile_number, hostile_number), min_size=length, max_size=length))
        history = np.array(points, dtype=np.float64).reshape(-1, 2)
        agents.append(Agent(draw(st.one_of(ids, st.just(f"a{i}"))), draw(types), history))
    conditioning = None
    if draw(st.booleans()):
        plans, length = draw(st.integers(0, 3)), draw(st.integers(0, 14))
        values = draw(st.lists(hostile_number, min_size=plans * length * 2, max_size=plans * length * 2))
        agent_id = draw(st.one_of(ids, st.sampled_from([a.id for a in agents] or ["robot"])))
        conditioning = Conditioning(agent_id, np.array(values, dtype=np.float64).reshape(plans, length, 2))
    return Scene(tuple(agents), conditioning)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(hostile_scenes(), st.integers(1, 14))
def test_hostile_scenes_are_refused_by_name_or_give_finite_features(scene, horizon):
    try:
        batch = build_batch([scene], CFG, horizon=horizon)
    except SceneError as error:
        assert error.field.startswith(("agents", "conditioning")) and error.reason, error
        assert str(error) == f"{error.field}: {error.reason}"
        return
    for name in ("history", "neighbors", "neighbor_count", "plan", "origin"):
        assert torch.isfinite(getattr(batch, name)).all(), name
    assert batch.plan.shape[1] == horizon


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenes(coords=coordinate), st.randoms(use_true_random=False))
def test_reordering_agents_permutes_rows_even_with_extreme_coordinates(scene, rnd):
    order = list(range(len(scene.agents)))
    rnd.shuffle(order)
    shuffled = Scene(tuple(scene.agents[i] for i in order), scene.conditioning)
    try:
        a = build_batch([scene], CFG)
    except SceneError:
        with pytest.raises(SceneError):
            build_batch([shuffled], CFG)
        return
    b = build_batch([shuffled], CFG)
    ka = {(scene.agents[int(r)].id, int(p)): i for i, (r, p) in enumerate(zip(a.row_agent, a.row_plan))}
    kb = {(shuffled.agents[int(r)].id, int(p)): i for i, (r, p) in enumerate(zip(b.row_agent, b.row_plan))}
    assert ka.keys() == kb.keys()
    for key, i in ka.items():
        j = kb[key]
        for name in ("history", "history_mask", "edge_mask", "plan", "plan_mask", "neighbor_count", "origin"):
            assert torch.equal(getattr(a, name)[i], getattr(b, name)[j]), name
        # Neighbour sums add the same float64 terms in another order before the cast to float32.
        scale = 1.0 + float(a.neighbors[i].abs().max())
        assert torch.allclose(a.neighbors[i], b.neighbors[j], rtol=1e-5, atol=1e-6 * scale)


@pytest.fixture(scope="module")
def eager_predictor():
    from model.inference import ScenePredictor
    from model.network import NHumanModel

    torch.manual_seed(0)
    network = NHumanModel(CFG).eval()
    return ScenePredictor(network, CFG)


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
)
@given(scenes(), st.randoms(use_true_random=False))
def test_most_likely_futures_follow_their_agent_whatever_the_order(eager_predictor, scene, rnd):
    from model.inference import Request

    order = list(range(len(scene.agents)))
    rnd.shuffle(order)
    shuffled = Scene(tuple(scene.agents[i] for i in order), scene.conditioning)
    [a], [b] = (eager_predictor.predict([Request(s, most_likely=True, seed=0)]) for s in (scene, shuffled))
    futures_a = {(p.agent_id, p.plan_index): p for p in a.predictions}
    futures_b = {(p.agent_id, p.plan_index): p for p in b.predictions}
    assert futures_a.keys() == futures_b.keys()
    for key, p in futures_a.items():
        q = futures_b[key]
        assert np.array_equal(p.latent, q.latent), key
        np.testing.assert_allclose(p.samples, q.samples, rtol=1e-4, atol=1e-3)
    assert {frozenset(e) for e in a.edges} == {frozenset(e) for e in b.edges}


# The heading frame ------------------------------------------------------------------------


def _turned(scene: Scene, angle: float, about: np.ndarray) -> Scene:
    """The scene rotated by ``angle`` radians about the point ``about``."""
    c, s = np.cos(angle), np.sin(angle)
    turn = np.array([[c, -s], [s, c]])

    def rotate(points: np.ndarray) -> np.ndarray:
        return (np.asarray(points) - about) @ turn.T + about

    agents = tuple(Agent(a.id, a.type, rotate(a.history)) for a in scene.agents)
    cond = scene.conditioning
    return Scene(agents, None if cond is None else Conditioning(cond.agent_id, rotate(cond.plans)))


@settings(max_examples=60, deadline=None)
@given(scenes())
def test_the_heading_frame_turns_every_row_to_its_present_velocity(scene):
    heading = CFG.replace(frame="heading")
    world, turned = build_batch([scene], CFG), build_batch([scene], heading)
    velocity = turned.history[:, -1, 2:4]
    speed = world.history[:, -1, 2:4].norm(dim=-1)
    assert torch.allclose(velocity[:, 0], speed, atol=1e-4 * (1 + speed.max()))
    assert torch.allclose(velocity[:, 1], torch.zeros_like(speed), atol=1e-4 * (1 + speed.max()))
    assert not world.heading.any()
    present = world.history[:, -1, 2:4]
    assert torch.allclose(turned.heading, torch.atan2(present[:, 1], present[:, 0]))
    assert torch.allclose(world.rotate(turned.heading).heading, -turned.heading)  # axes turn against the features
    # A rotation keeps every feature's length: history, neighbours and plans alike.
    for name in ("history", "neighbors", "plan"):
        a, b = getattr(world, name), getattr(turned, name)
        lengths = [x.reshape(x.shape[0], -1, 2).norm(dim=-1) for x in (a, b)]
        scale = 1 + (float(lengths[0].max()) if lengths[0].numel() else 0.0)
        assert torch.allclose(*lengths, rtol=1e-4, atol=1e-4 * scale), name


def test_heading_frame_predictions_turn_with_the_scene_and_world_frame_ones_do_not() -> None:
    from model.inference import Request, ScenePredictor
    from model.network import NHumanModel
    from tests.scenes import crowd

    scene, angle, about = crowd(5, seed=3), 1.1, np.array([2.0, -1.0])
    c, s = np.cos(angle), np.sin(angle)
    turn = np.array([[c, -s], [s, c]])
    largest = {}
    for frame in ("heading", "world"):
        config = CFG.replace(frame=frame)
        torch.manual_seed(0)
        predictor = ScenePredictor(NHumanModel(config).eval(), config)
        scenes_ = (scene, _turned(scene, angle, about))
        [a], [b] = (predictor.predict([Request(s, num_samples=6, seed=5)]) for s in scenes_)
        gaps = [
            np.abs((np.asarray(p.samples, np.float64) - about) @ turn.T + about - np.asarray(q.samples)).max()
            for p, q in zip(a.predictions, b.predictions, strict=True)
        ]
        largest[frame] = max(gaps)
    assert largest["heading"] < 1e-3, largest  # the same futures, turned
    assert largest["world"] > 1e-2, largest  # an untrained world-frame network sees a different scene
