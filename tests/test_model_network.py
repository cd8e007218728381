"""The network: shapes, gradients, likelihood, TorchScript parity, locality, invariances."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model import native
from model.config import ModelConfig
from model.export import script
from model.graph import Agent, Conditioning, Scene, build_batch
from model.inference import Request, ScenePredictor
from model.network import NHumanModel, TypedLSTM, parameter_count
from tests.scenes import crowd, plan_from, walker

CFG = ModelConfig()
TWO_TYPES = ModelConfig(node_types=("PEDESTRIAN", "BIKE"))


def make_model(config: ModelConfig = CFG, seed: int = 0) -> NHumanModel:
    torch.manual_seed(seed)
    return NHumanModel(config).eval()


def training_batch(config: ModelConfig, scene: Scene, seed: int = 0):
    rng = np.random.default_rng(seed)
    n = len(scene.agents)
    starts = np.stack([a.history[-1] for a in scene.agents])
    steps = rng.normal(0, 0.4, size=(n, config.horizon, 2)).cumsum(axis=1)
    return build_batch([scene], config, futures=[starts[:, None] + steps])


def test_sample_and_most_likely_shapes():
    model = make_model()
    scene = crowd(6, plans=2)
    predictor = ScenePredictor(model, CFG)
    [out] = predictor.predict([Request(scene, num_samples=7, seed=1)])
    assert len(out.predictions) == 6 * 2
    for pred in out.predictions:
        assert pred.samples.shape == (7, 12, 2) and pred.samples.dtype == np.float32
        assert pred.latent.shape == (7,)
        assert ((pred.latent >= 0) & (pred.latent < 25)).all()
        assert pred.plan_index in (0, 1)
    [ml] = predictor.predict([Request(scene, most_likely=True, horizon=12)])
    assert all(p.samples.shape == (1, 12, 2) for p in ml.predictions)


def test_samples_start_near_the_present_and_respect_the_speed_cap():
    model = make_model()
    with torch.no_grad():  # make the mixture absurdly fast: means of ~1000 m/s
        for node_model in model.node_models.values():
            node_model.mixture_head.bias[16:48] = 1000.0
    scene = crowd(4)
    [out] = ScenePredictor(model, CFG).predict([Request(scene, num_samples=30, seed=3)])
    for pred in out.predictions:
        agent = next(a for a in scene.agents if a.id == pred.agent_id)
        path = np.concatenate([np.repeat(agent.history[-1][None, None], 30, 0), pred.samples], axis=1)
        speeds = np.linalg.norm(np.diff(path, axis=1), axis=-1) / CFG.dt
        assert speeds.max() <= CFG.max_speed * (1 + 1e-4)
        assert speeds.max() > CFG.max_speed * 0.99  # the cap really bit


def test_gradients_reach_every_sub_network():
    model = make_model(TWO_TYPES).train()
    scene = crowd(12, kinds=("PEDESTRIAN", "BIKE"), spacing=1.0)
    batch = training_batch(TWO_TYPES, scene)
    assert batch.plan_mask.any() and batch.edge_mask.any(dim=0).all()
    model.loss(batch.network_inputs(), batch.future, kl_weight=1.0)["loss"].backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert missing == []


def test_exact_log_likelihood_bounds_the_elbo():
    model = make_model()
    batch = training_batch(CFG, crowd(8, spacing=1.0))
    with torch.no_grad():
        exact = model.log_likelihood(batch.network_inputs(), batch.future)
        parts = model.loss(batch.network_inputs(), batch.future, kl_weight=1.0)
    assert exact.shape == (batch.num_rows,)
    assert torch.isfinite(exact).all()
    # -ELBO >= NLL, by Jensen; the reported nll is the exact one.
    assert parts["loss"] >= parts["nll"] - 1e-3
    assert parts["nll"] == pytest.approx(-exact.mean().item(), rel=1e-5)


def test_exact_log_likelihood_sums_over_every_latent_value():
    model = make_model()
    batch = training_batch(CFG, crowd(3))
    with torch.no_grad():
        _, per_latent, prior = model.latent_log_likelihoods(batch.network_inputs(), batch.future)
        log_prior = model.joint_log_prior(prior)
        exact = model.log_likelihood(batch.network_inputs(), batch.future)
    assert per_latent.shape == (batch.num_rows, 25)
    assert torch.allclose(log_prior.exp().sum(dim=1), torch.ones(batch.num_rows), atol=1e-5)
    offset = model.position_log_density_offset(12)
    by_hand = torch.log((log_prior.exp() * per_latent.exp()).sum(dim=1)) + offset
    assert torch.allclose(exact, by_hand, atol=1e-3)


def test_a_few_optimisation_steps_lower_the_loss():
    model = make_model().train()
    batch = training_batch(CFG, crowd(8, spacing=1.0))
    optim = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(15):
        optim.zero_grad()
        loss = model.loss(batch.network_inputs(), batch.future, kl_weight=0.5)["loss"]
        loss.backward()
        optim.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] - 1.0


def test_torchscript_matches_eager_for_samples_and_most_likely():
    model = make_model(TWO_TYPES)
    scripted = script(model)
    scene = crowd(9, kinds=("PEDESTRIAN", "BIKE"), plans=2)
    eager_p = ScenePredictor(model, TWO_TYPES, decoder="torchscript")
    script_p = ScenePredictor(scripted, TWO_TYPES, decoder="torchscript")
    for request in (Request(scene, num_samples=11, seed=5), Request(scene, most_likely=True)):
        [a], [b] = eager_p.predict([request]), script_p.predict([request])
        for x, y in zip(a.predictions, b.predictions, strict=True):
            assert x.agent_id == y.agent_id
            np.testing.assert_allclose(x.samples, y.samples, atol=1e-4)
            np.testing.assert_array_equal(x.latent, y.latent)


def test_same_seed_same_samples_and_no_global_rng_touched():
    predictor = ScenePredictor(make_model(), CFG)
    scene = crowd(5)
    state = torch.get_rng_state()
    [a] = predictor.predict([Request(scene, seed=42)])
    [b] = predictor.predict([Request(scene, seed=42)])
    [c] = predictor.predict([Request(scene, seed=43)])
    assert torch.equal(state, torch.get_rng_state())
    for x, y, z in zip(a.predictions, b.predictions, c.predictions, strict=True):
        np.testing.assert_array_equal(x.samples, y.samples)
        assert not np.array_equal(x.samples, z.samples)


def test_a_scene_predicts_the_same_alone_or_batched_with_others():
    predictor = ScenePredictor(make_model(), CFG)
    scenes = [crowd(4, seed=1), crowd(7, seed=2, plans=2), crowd(2, seed=3)]
    requests = [Request(s, num_samples=5 + i, seed=10 + i) for i, s in enumerate(scenes)]
    together = predictor.predict(requests)
    for request, joint in zip(requests, together, strict=True):
        [alone] = predictor.predict([request])
        assert alone.edges == joint.edges
        for x, y in zip(alone.predictions, joint.predictions, strict=True):
            np.testing.assert_allclose(x.samples, y.samples, atol=1e-4)
            np.testing.assert_array_equal(x.latent, y.latent)


def test_an_agents_plans_share_its_noise_and_answers_do_not_alias():
    """Noise is drawn per agent and shared by its plans (common random numbers): two equal
    plans give the same futures, bit for bit, in a batch with other scenes too; each answer
    is its own contiguous block, which a caller may change without touching another's."""
    predictor = ScenePredictor(make_model(), CFG)
    scene = crowd(5, seed=4, plans=1)
    plan = scene.conditioning.plans[0]
    twice = Scene(scene.agents, Conditioning(scene.conditioning.agent_id, np.stack([plan, plan])))
    requests = [Request(crowd(3, seed=6), num_samples=4, seed=1), Request(twice, num_samples=6, seed=2)]
    _, answer = predictor.predict(requests)
    by_plan = {(p.agent_id, p.plan_index): p for p in answer.predictions}
    agents = {agent for agent, _ in by_plan}
    assert len(by_plan) == 2 * len(agents) == 2 * (len(scene.agents) - 1)
    for agent in agents:
        a, b = by_plan[(agent, 0)], by_plan[(agent, 1)]
        np.testing.assert_array_equal(a.samples, b.samples)
        np.testing.assert_array_equal(a.latent, b.latent)
    first, second = answer.predictions[0], answer.predictions[1]
    assert first.samples.flags.c_contiguous and first.samples.dtype == np.float32
    assert first.latent.dtype == np.int64
    before = second.samples.copy()
    first.samples[...] += 1.0  # in place
    np.testing.assert_array_equal(second.samples, before)


def test_scripted_a_scene_predicts_the_same_alone_or_batched_to_float_rounding():
    """A scene batched with others gets its answer to float rounding, not bit for bit: BLAS
    picks other kernels for other matrix widths (MKL: below 12 columns), whose sums round
    differently in the last bit. Alone, the same request and seed give the same bits."""
    predictor = ScenePredictor(script(make_model()), CFG)
    scenes = [crowd(4, seed=1), crowd(7, seed=2, plans=2), crowd(2, seed=3), crowd(10, seed=4)]
    requests = [Request(s, num_samples=5 + 4 * i, seed=10 + i) for i, s in enumerate(scenes)]
    for mode in (False, True):
        reqs = [Request(r.scene, num_samples=r.num_samples, seed=r.seed, most_likely=mode) for r in requests]
        together = predictor.predict(reqs)
        for request, joint in zip(reqs, together, strict=True):
            [alone], [again] = predictor.predict([request]), predictor.predict([request])
            for x, y, z in zip(alone.predictions, joint.predictions, again.predictions, strict=True):
                np.testing.assert_allclose(x.samples, y.samples, rtol=0, atol=1e-5)
                np.testing.assert_array_equal(x.latent, y.latent)
                np.testing.assert_array_equal(x.samples, z.samples)


@pytest.mark.parametrize("agents", [2, 5, 15])
def test_narrow_decoder_calls_are_padded_and_give_the_unpadded_answer(agents):
    """2 to 15 decoder rows are padded to 16 (MKL's narrow-matrix path is ~3x slower); the
    copies are dropped, and the answer is the unpadded one to float rounding."""
    config = CFG.replace(most_likely_latent="argmax")  # one most-likely decoder row per person
    model = make_model(config)
    scene = crowd(agents, seed=agents)
    requests = (Request(scene, most_likely=True), Request(scene, num_samples=1, seed=3))
    widths: list[int] = []
    for node_model in model.node_models.values():
        decode = node_model.decode
        node_model.decode = lambda *a, decode=decode: widths.append(a[2].shape[0]) or decode(*a)
    padded = [ScenePredictor(model, config, decoder="torchscript").predict([r]) for r in requests]
    model.min_decoder_rows = 1  # no padding
    plain = [ScenePredictor(model, config, decoder="torchscript").predict([r]) for r in requests]
    assert widths == [16, 16, agents, agents]
    for [a], [b] in zip(padded, plain, strict=True):
        assert len(a.predictions) == agents
        for x, y in zip(a.predictions, b.predictions, strict=True):
            assert x.samples.shape == y.samples.shape == (1, 12, 2)
            np.testing.assert_allclose(x.samples, y.samples, rtol=0, atol=1e-5)
            np.testing.assert_array_equal(x.latent, y.latent)


def test_the_sigmoid_only_cell_is_the_lstm_cell():
    """_lstm_cell takes the cell pre-activation doubled (tanh(x) = 2 sigmoid(2x) - 1)."""
    from model.network import _gate_scale, _lstm_cell

    torch.manual_seed(0)
    h = 16
    gates = torch.randn(30, 4 * h) * 4.0
    c = torch.randn(30, h)
    i, f, o, g = gates.split(h, dim=1)
    c_ref = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
    h_ref = torch.sigmoid(o) * torch.tanh(c_ref)
    h_new, c_new = _lstm_cell(gates * _gate_scale(h), c, h, 1)
    torch.testing.assert_close(h_new, h_ref, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(c_new, c_ref, atol=1e-6, rtol=1e-5)


def test_parameter_count_depends_on_types_not_on_nodes_or_edges():
    model = make_model()
    count = parameter_count(model)
    # Same model, scenes of 2 and 40 agents: nothing is created per node.
    predictor = ScenePredictor(model, CFG)
    predictor.predict([Request(crowd(2), num_samples=2, seed=0)])
    predictor.predict([Request(crowd(40, spacing=1.0), num_samples=2, seed=0)])
    assert parameter_count(model) == count
    two = parameter_count(NHumanModel(TWO_TYPES))
    three = parameter_count(NHumanModel(ModelConfig(node_types=("A", "B", "C"))))
    assert count < two < three


def test_a_node_far_from_the_conditioning_agent_ignores_the_plan():
    model = make_model()
    robot = walker("robot", (0.0, 0.0), (1.0, 0.0))
    near = walker("near", (2.0, 0.5), (0.0, 0.1))
    far = walker("far", (30.0, 0.0), (0.0, 1.0))
    plans = np.stack([plan_from(robot, (1.5, 0.0)), plan_from(robot, (0.0, -1.5))])
    scene = Scene((robot, near, far), Conditioning("robot", plans))
    [out] = ScenePredictor(model, CFG).predict([Request(scene, most_likely=True)])
    futures = {(p.agent_id, p.plan_index): p.samples[0] for p in out.predictions}
    np.testing.assert_array_equal(futures[("far", 0)], futures[("far", 1)])
    assert np.abs(futures[("near", 0)] - futures[("near", 1)]).max() > 1e-3


def test_reordering_agents_does_not_change_any_most_likely_future():
    model = make_model(TWO_TYPES)
    scene = crowd(8, kinds=("PEDESTRIAN", "BIKE"), spacing=1.2, plans=2)
    order = np.random.default_rng(0).permutation(len(scene.agents))
    shuffled = Scene(tuple(scene.agents[i] for i in order), scene.conditioning)
    predictor = ScenePredictor(model, TWO_TYPES)
    [a] = predictor.predict([Request(scene, most_likely=True)])
    [b] = predictor.predict([Request(shuffled, most_likely=True)])
    key = lambda p: (p.agent_id, p.plan_index)  # noqa: E731
    by_a = {key(p): p for p in a.predictions}
    for p in b.predictions:
        np.testing.assert_allclose(p.samples, by_a[key(p)].samples, atol=1e-4)
        assert p.latent[0] == by_a[key(p)].latent[0]
    assert {frozenset(e) for e in a.edges} == {frozenset(e) for e in b.edges}


@pytest.mark.parametrize(
    "changes",
    [
        {"latent_variables": 1, "latent_values": 1, "mixture_components": 1},
        {"latent_variables": 2, "latent_values": 5, "mixture_components": 1},
        {"latent_variables": 1, "latent_values": 1, "mixture_components": 16},
        {"edge_combine": "mean"},
        {"edge_influence": "sum"},
        {"edge_influence": "max"},
        {"edge_radius": 1.0},
        {"use_acceleration": True},
    ],
)
def test_every_ablation_is_a_config_value_that_trains_and_scripts(changes):
    config = CFG.replace(**changes)
    model = make_model(config).train()
    batch = training_batch(config, crowd(5, spacing=1.0))
    model.loss(batch.network_inputs(), batch.future)["loss"].backward()
    scripted = script(model)
    request = Request(crowd(5), num_samples=3, seed=2)
    [a] = ScenePredictor(model.eval(), config, decoder="torchscript").predict([request])
    [b] = ScenePredictor(scripted, config, decoder="torchscript").predict([request])
    np.testing.assert_allclose(a.predictions[0].samples, b.predictions[0].samples, atol=1e-4)
    assert a.predictions[0].latent.max() < config.num_latents


def test_scene_without_conditioning_predicts_every_agent_with_no_plan():
    scene = Scene((walker("a", (0.0, 0.0), (1.0, 0.0)), Agent("b", "PEDESTRIAN", np.array([[1.0, 1.0]]))))
    [out] = ScenePredictor(make_model(), CFG).predict([Request(scene, num_samples=2, seed=0)])
    assert [(p.agent_id, p.plan_index) for p in out.predictions] == [("a", None), ("b", None)]
    assert out.edges == [("a", "b")]


def test_bfloat16_decoder_is_an_opt_in_that_stays_close_to_float32(emulated_bfloat16):
    model = make_model()
    scripted = script(model)
    request = Request(crowd(6), num_samples=8, seed=4)
    exact = ScenePredictor(scripted, CFG)
    [a] = exact.predict([request])
    fast = ScenePredictor(scripted, CFG, precision="bfloat16")
    [b] = fast.predict([request])
    diffs = [np.abs(x.samples - y.samples).max() for x, y in zip(a.predictions, b.predictions, strict=True)]
    assert 0 < max(diffs) < 0.05  # it really ran in bfloat16, and stayed close
    fast.set_precision("float32")
    [c] = fast.predict([request])
    np.testing.assert_array_equal(a.predictions[0].samples, c.predictions[0].samples)
    with pytest.raises(ValueError, match="precision"):
        ScenePredictor(model, CFG, precision="float16")


def test_typed_lstm_is_the_standard_lstm():
    """The sigmoid-only cell (tanh as 2 sigmoid(2x) - 1) computes exactly torch's LSTM."""
    torch.manual_seed(3)
    ours = TypedLSTM(1, 5, 7)
    ref = torch.nn.LSTM(5, 7, batch_first=True)
    h = 7
    # ours: (In, 4H) in gate order (i, f, o, g); torch: (4H, In) in order (i, f, g, o)
    order = torch.cat([torch.arange(0, 2 * h), torch.arange(3 * h, 4 * h), torch.arange(2 * h, 3 * h)])
    with torch.no_grad():
        ref.weight_ih_l0.copy_(ours.weight_ih[0].t()[order])
        ref.weight_hh_l0.copy_(ours.weight_hh[0].t()[order])
        ref.bias_ih_l0.copy_(ours.bias[0, 0][order])
        ref.bias_hh_l0.zero_()
    x = torch.randn(4, 6, 5) * 3.0
    h_ours, c_ours = ours(x.unsqueeze(0), torch.ones(1, 4, 6, dtype=torch.bool))
    _, (h_ref, c_ref) = ref(x)
    torch.testing.assert_close(h_ours[0], h_ref[0], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(c_ours[0], c_ref[0], atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("decoder", ["torchscript", "native"])
def test_most_likely_is_the_prior_weighted_mean_of_each_latent_values_mode_future(decoder):
    """Default most_likely: every latent value's mode future, weighted by p(z|x); "argmax"
    (the paper's) is the most probable value's alone; both report the most probable value."""
    if decoder == "native" and not native.available():
        pytest.skip("no C++ compiler here")
    model = make_model(seed=3)
    paper = make_model(CFG.replace(most_likely_latent="argmax"), seed=3)
    scene = crowd(6, seed=8)
    [expected] = ScenePredictor(model, CFG, decoder=decoder).predict([Request(scene, most_likely=True)])
    [argmax] = ScenePredictor(paper, paper.config, decoder=decoder).predict([Request(scene, most_likely=True)])
    batch = build_batch([scene], CFG)
    inputs = batch.network_inputs()
    with torch.no_grad():
        x = model.encode(*inputs)
        logits = model.prior_logits(x, inputs[5])
        weights = model.joint_log_prior(logits).exp()  # (B, Z)
        z_count = weights.shape[1]
        futures = []
        for z in range(z_count):
            rows = torch.arange(x.shape[0])
            latent = torch.full((x.shape[0],), z, dtype=torch.long)
            zeros = x.new_zeros(x.shape[0], CFG.horizon)
            actions = model._decode_all(
                x, inputs[5], rows, latent, inputs[0][:, -1, 2:4], zeros, zeros[..., None].expand(-1, -1, 2), True
            )
            futures.append(model._to_positions(actions))
        futures = torch.stack(futures, dim=1)  # (B, Z, S, 2)
        mean = (weights[:, :, None, None] * futures).sum(dim=1)
        best = weights.argmax(dim=1)
    origin = {a.id: np.asarray(a.history)[-1, :2] for a in scene.agents}
    by_row = {scene.agents[i].id: r for r, i in enumerate(batch.row_agent)}
    for e, a in zip(expected.predictions, argmax.predictions, strict=True):
        r = by_row[e.agent_id]
        assert e.samples.shape == a.samples.shape == (1, CFG.horizon, 2)
        np.testing.assert_allclose(e.samples[0] - origin[e.agent_id], mean[r].numpy(), rtol=0, atol=1e-4)
        np.testing.assert_allclose(a.samples[0] - origin[a.agent_id], futures[r, best[r]].numpy(), rtol=0, atol=1e-4)
        assert e.latent[0] == a.latent[0] == int(best[r])
    # the mean of the 25 committed futures is not any one of them
    assert max(np.abs(e.samples - a.samples).max() for e, a in zip(expected.predictions, argmax.predictions)) > 1e-3
