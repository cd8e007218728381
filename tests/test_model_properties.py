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
