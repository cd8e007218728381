"""Graph building and featurisation on small hand-built scenes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.config import ModelConfig
from model.graph import Agent, Conditioning, GraphBatch, Scene, SceneError, build_batch
from tests.scenes import crowd, plan_from, walker

CFG = ModelConfig()
TWO_TYPES = ModelConfig(node_types=("PEDESTRIAN", "BIKE"))


def rows_of(batch: GraphBatch, agent: int) -> list[int]:
    return [i for i in range(batch.num_rows) if batch.row_agent[i] == agent]


def test_edge_joins_agents_closer_than_radius_only():
    scene = Scene(
        (
            Agent("a", "PEDESTRIAN", np.array([[0.0, 0.0]])),
            Agent("b", "PEDESTRIAN", np.array([[2.99, 0.0]])),  # 2.99 m from a: edge
            Agent("c", "PEDESTRIAN", np.array([[0.0, 3.0]])),  # exactly the radius from a: no edge
            Agent("d", "PEDESTRIAN", np.array([[10.0, 10.0]])),  # far from everyone
        )
    )
    batch = build_batch([scene], CFG)
    assert batch.edges == [[(0, 1)]]
    by_agent = {int(a): bool(batch.edge_mask[i, 0]) for i, a in enumerate(batch.row_agent)}
    assert by_agent == {0: True, 1: True, 2: False, 3: False}


def test_edges_use_the_present_position_not_the_past():
    near_then_far = Agent("a", "PEDESTRIAN", np.array([[0.0, 0.0], [10.0, 0.0]]))
    other = Agent("b", "PEDESTRIAN", np.array([[0.5, 0.0], [0.5, 0.0]]))
    assert build_batch([Scene((near_then_far, other))], CFG).edges == [[]]


def test_single_agent_has_no_edges_and_one_row():
    batch = build_batch([Scene((walker("solo", (1.0, 1.0), (1.0, 0.0)),))], CFG)
    assert batch.num_rows == 1
    assert batch.edges == [[]]
    assert not batch.edge_mask.any()
    assert torch.all(batch.neighbors == 0)
    assert not batch.plan_mask.any()


def test_neighbour_states_are_summed_per_edge_type_relative_to_the_modeled_node():
    # a (PEDESTRIAN) at the origin; b, c PEDESTRIAN and d BIKE around it, all still.
    still = lambda name, kind, x, y: Agent(name, kind, np.array([[x, y], [x, y]]))  # noqa: E731
    scene = Scene(
        (
            still("a", "PEDESTRIAN", 0.0, 0.0),
            still("b", "PEDESTRIAN", 1.0, 0.0),
            still("c", "PEDESTRIAN", 0.0, 2.0),
            still("d", "BIKE", -1.0, -1.0),
        )
    )
    batch = build_batch([scene], TWO_TYPES)
    row = rows_of(batch, 0)[0]
    present = batch.neighbors[row, :, -1]  # (K, D) at the present step
    assert present[0, :2].tolist() == pytest.approx([1.0, 2.0])  # b + c, PEDESTRIAN neighbours
    assert present[1, :2].tolist() == pytest.approx([-1.0, -1.0])  # d, the BIKE neighbour
    assert batch.neighbor_count[row, :, -1].tolist() == [2.0, 1.0]
    assert batch.edge_mask[row].tolist() == [True, True]
    # The only observed steps are the last two; earlier steps carry nothing.
    assert batch.neighbor_count[row, :, :-2].sum() == 0
    # Rows are sorted by node type: the BIKE row comes last.
    assert batch.row_type.tolist() == [0, 0, 0, 1]


def test_short_histories_are_masked_and_aligned_on_the_present():
    long = walker("long", (0.0, 0.0), (1.0, 0.0), steps=20)
    short = walker("short", (1.0, 1.0), (0.0, 1.0), steps=3)
    single = Agent("single", "PEDESTRIAN", np.array([[2.0, 2.0]]))
    batch = build_batch([Scene((long, short, single))], CFG)
    masks = {int(a): batch.history_mask[i].tolist() for i, a in enumerate(batch.row_agent)}
    assert masks[0] == [True] * 8  # a longer history uses its last 8 points
    assert masks[1] == [False] * 5 + [True] * 3
    assert masks[2] == [False] * 7 + [True]
    single_row = rows_of(batch, 2)[0]
    assert torch.all(batch.history[single_row] == 0)  # at its own present, not moving
    long_row = rows_of(batch, 0)[0]
    # Relative positions end at zero; the longer history's first kept point has a velocity
    # computed from the point before the window, not zero.
    assert batch.history[long_row, -1, :2].tolist() == [0.0, 0.0]
    assert batch.history[long_row, 0, 2:4].tolist() == pytest.approx([1.0, 0.0])


def test_velocity_is_a_backward_difference():
    history = np.array([[0.0, 0.0], [0.4, 0.0], [1.2, 0.4]])
    batch = build_batch([Scene((Agent("a", "PEDESTRIAN", history),))], CFG)
    vel = batch.history[0, -3:, 2:4].tolist()
    assert vel[0] == [0.0, 0.0]  # first known point: no previous point
    assert vel[1] == pytest.approx([1.0, 0.0])  # (0.4 - 0.0) / 0.4
    assert vel[2] == pytest.approx([2.0, 1.0])  # (1.2 - 0.4) / 0.4, (0.4 - 0.0) / 0.4


def test_acceleration_is_a_backward_difference_of_velocity():
    cfg = CFG.replace(use_acceleration=True)
    history = np.array([[0.0, 0.0], [0.4, 0.0], [1.2, 0.0], [2.4, 0.0]])
    batch = build_batch([Scene((Agent("a", "PEDESTRIAN", history),))], cfg)
    acc = batch.history[0, -4:, 4].tolist()
    assert acc == pytest.approx([0.0, 0.0, 2.5, 2.5])  # (2 - 1) / 0.4, (3 - 2) / 0.4


def test_history_features_never_depend_on_the_future():
    """Features at the present are the same whatever happens after it."""
    scene = crowd(6, seed=3)
    rng = np.random.default_rng(0)
    futures = [rng.normal(size=(len(scene.agents), 12, 2)) * 5 for _ in range(2)]
    a = build_batch([scene], CFG, futures=[futures[0]])
    b = build_batch([scene], CFG, futures=[futures[1]])
    plain = build_batch([scene], CFG)
    for name in ("history", "history_mask", "neighbors", "neighbor_count", "edge_mask", "plan", "plan_mask"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
        assert torch.equal(getattr(a, name), getattr(plain, name)), name
    assert not torch.equal(a.future, b.future)


def test_several_plans_make_one_row_per_agent_and_plan():
    scene = crowd(5, plans=3)
    batch = build_batch([scene], CFG)
    assert batch.num_rows == 5 * 3
    assert sorted(zip(batch.row_agent.tolist(), batch.row_plan.tolist(), strict=True)) == [
        (a, p) for a in range(5) for p in range(3)
    ]
    assert batch.plan.shape == (15, 12, 4)
    assert "robot" not in [scene.agents[a].id for a in batch.row_agent]


def test_plan_features_are_relative_and_only_for_connected_agents():
    robot = walker("robot", (0.0, 0.0), (1.0, 0.0))
    near = walker("near", (1.0, 1.0), (0.0, 0.0))
    far = walker("far", (50.0, 0.0), (0.0, 0.0))
    plan = plan_from(robot, (1.0, 0.0))
    batch = build_batch([Scene((robot, near, far), Conditioning("robot", plan[None]))], CFG)
    near_row, far_row = rows_of(batch, 1)[0], rows_of(batch, 2)[0]
    assert bool(batch.plan_mask[near_row]) and not bool(batch.plan_mask[far_row])
    robot_now = robot.history[-1]
    expected = plan[0] - near.history[-1]
    assert batch.plan[near_row, 0, :2].tolist() == pytest.approx(expected.tolist())
    assert batch.plan[near_row, 0, 2:4].tolist() == pytest.approx(((plan[0] - robot_now) / 0.4).tolist())
    assert torch.all(batch.plan[far_row] == 0)


def test_agents_of_several_types_go_in_one_batch_sorted_by_type():
    scene = crowd(7, kinds=("BIKE", "PEDESTRIAN"))
    batch = build_batch([scene], TWO_TYPES)
    types = batch.row_type.tolist()
    assert types == sorted(types) and set(types) == {0, 1}


def test_many_scenes_batch_like_each_alone():
    scenes = [crowd(4, seed=1), crowd(6, seed=2, plans=2)]
    both = build_batch(scenes, CFG)
    alone = [build_batch([s], CFG) for s in scenes]
    assert both.num_rows == sum(b.num_rows for b in alone)
    for s, single in enumerate(alone):
        rows = np.nonzero(both.row_scene == s)[0]
        assert torch.equal(both.history[rows], single.history)
        assert torch.equal(both.neighbors[rows], single.neighbors)
        assert both.edges[s] == single.edges[0]
    merged = GraphBatch.concat(alone)
    assert torch.equal(merged.history, both.history)
    assert merged.row_scene.tolist() == both.row_scene.tolist()


def test_rotation_keeps_lengths_and_turns_vectors():
    batch = build_batch([crowd(4, seed=5)], CFG, futures=[np.zeros((5, 12, 2)) + 1.0])
    turned = batch.rotate(torch.full((batch.num_rows,), np.pi / 2))
    before = batch.history[..., 2:4].norm(dim=-1)
    after = turned.history[..., 2:4].norm(dim=-1)
    assert torch.allclose(before, after, atol=1e-5)
    x, y = batch.history[..., 2], batch.history[..., 3]
    assert torch.allclose(turned.history[..., 2], -y, atol=1e-5)
    assert torch.allclose(turned.history[..., 3], x, atol=1e-5)
    assert torch.equal(turned.edge_mask, batch.edge_mask)


@pytest.mark.parametrize(
    ("scene", "field"),
    [
        (Scene(()), "agents"),
        (Scene((Agent("a", "ROBOT", np.zeros((2, 2))),)), "agents[0].type"),
        (Scene((Agent("a", "PEDESTRIAN", np.array([[0.0, np.nan]])),)), "agents[0].history"),
        (Scene((Agent("a", "PEDESTRIAN", np.array([[0.0, np.inf]])),)), "agents[0].history"),
        (Scene((Agent("a", "PEDESTRIAN", np.zeros((0, 2))),)), "agents[0].history"),
        (Scene((Agent("a", "PEDESTRIAN", np.zeros((3, 3))),)), "agents[0].history"),
        (
            Scene((Agent("a", "PEDESTRIAN", np.zeros((1, 2))), Agent("a", "PEDESTRIAN", np.ones((1, 2))))),
            "agents[1].id",
        ),
        (
            Scene((Agent("a", "PEDESTRIAN", np.zeros((1, 2))),), Conditioning("b", np.zeros((1, 12, 2)))),
            "conditioning.agent_id",
        ),
        (
            Scene(
                (Agent("a", "PEDESTRIAN", np.zeros((1, 2))), Agent("r", "PEDESTRIAN", np.ones((1, 2)))),
                Conditioning("r", np.zeros((1, 5, 2))),
            ),
            "conditioning.plans[0]",
        ),
        (
            Scene(
                (Agent("a", "PEDESTRIAN", np.zeros((1, 2))), Agent("r", "PEDESTRIAN", np.ones((1, 2)))),
                Conditioning("r", np.full((2, 12, 2), np.nan)),
            ),
            "conditioning.plans[0]",
        ),
        (Scene((Agent("r", "PEDESTRIAN", np.zeros((1, 2))),), Conditioning("r", np.zeros((1, 12, 2)))), "agents"),
    ],
)
def test_unusable_scenes_raise_an_error_naming_the_field(scene, field):
    with pytest.raises(SceneError) as info:
        build_batch([scene], CFG)
    assert info.value.field == field
    assert str(info.value).startswith(f"{field}: ")


def test_the_first_bad_history_is_named_whatever_the_later_ones_hold() -> None:
    """The all-at-once check falls back to the field-by-field one, which names agents[0]'s
    shape even when a later history overflows float64 or is not numeric at all."""
    for later in ([[10**400, 0.0]], [["x", 1.0]], [[1.0, 2.0], [3.0]]):
        scene = Scene((Agent("a", "PEDESTRIAN", np.zeros(4)), Agent("b", "PEDESTRIAN", later)))
        with pytest.raises(SceneError) as caught:
            build_batch([scene], CFG)
        assert caught.value.field == "agents[0].history"
