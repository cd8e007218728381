"""The latent: the sampled-z objective against the exact one, the diagnostics, and the fork with two modes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.config import ModelConfig
from model.network import NHumanModel
from tests.scenes import crowd
from training.config import TrainConfig
from training.diagnostics import latent_diagnostics, one_way_r2
from training.synthetic import fork_batch, fork_report
from training.train import _LossModule, kl_weight_at, optimiser_step, state_scale_from

SMALL = ModelConfig(
    edge_hidden=4,
    edge_influence_hidden=4,
    history_hidden=16,
    plan_hidden=8,
    future_hidden=16,
    latent_mlp_hidden=16,
    decoder_hidden=32,
)


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    """The machine is shared: one intra-op thread, as training uses by default."""


def _model(config: ModelConfig = SMALL, seed: int = 0) -> tuple[NHumanModel, object]:
    torch.manual_seed(seed)
    batch, _ = fork_batch(16, config, seed)
    model = NHumanModel(config)
    model.state_scale.copy_(state_scale_from([batch], config))
    return model, batch


def test_one_latent_code_gives_the_enumerated_likelihood_of_that_value():
    model, batch = _model()
    inputs = batch.network_inputs()
    with torch.no_grad():
        x, per_latent, _ = model.latent_log_likelihoods(inputs, batch.future)
        for j in (0, 7, 24):
            code = model.latent_onehots[j].expand(batch.num_rows, -1)
            one = model.sampled_log_likelihoods(inputs, x, code, batch.future)
            torch.testing.assert_close(one, per_latent[:, j], rtol=1e-5, atol=1e-3)


def test_sampled_reconstruction_is_unbiased_for_the_exact_expectation():
    """The mean over many z ~ q draws of log p(y|x,z) approaches sum_z q(z) log p(y|x,z)."""
    model, batch = _model()
    torch.manual_seed(1)
    with torch.no_grad():
        exact = model.loss(batch.network_inputs(), batch.future, 1.0)["reconstruction"]
        sampled = model.loss(batch.network_inputs(), batch.future, 1.0, latent_samples=400)["reconstruction"]
    assert float(sampled) == pytest.approx(float(exact), rel=0.02, abs=0.05)


def test_sampled_objective_trains_q_through_the_straight_through_code():
    model, batch = _model()
    model.loss(batch.network_inputs(), batch.future, 0.0, latent_samples=1)["loss"].backward()
    posterior = model.node_models["PEDESTRIAN"].posterior[0].weight.grad
    assert posterior is not None and float(posterior.abs().sum()) > 0


def test_kl_floor_holds_the_kl_term_up_but_not_the_reported_kl():
    model, batch = _model()
    with torch.no_grad():
        plain = model.loss(batch.network_inputs(), batch.future, 1.0, latent_samples=1)
        torch.manual_seed(0)
        floored = model.loss(batch.network_inputs(), batch.future, 1.0, latent_samples=1, kl_floor=5.0)
    assert float(floored["kl"]) == pytest.approx(float(plain["kl"]))
    # Two latent variables floored at 5 nats each: the loss carries 10 nats of KL.
    assert float(floored["loss"]) == pytest.approx(float(floored["reconstruction"]) + 10.0, abs=1e-3)


def test_marginal_objective_is_the_exact_nll():
    model, batch = _model()
    with torch.no_grad():
        out = model.loss(batch.network_inputs(), batch.future, objective="marginal")
        exact = -model.log_likelihood(batch.network_inputs(), batch.future).mean()
    assert float(out["loss"]) == pytest.approx(float(exact), rel=1e-5)


def test_loss_rejects_an_unknown_objective():
    model, batch = _model()
    with pytest.raises(ValueError, match="objective"):
        model.loss(batch.network_inputs(), batch.future, objective="elbo2")


def test_sigmoid_kl_schedule_rises_from_start_to_one():
    cfg = TrainConfig(kl_schedule="sigmoid", kl_anneal_steps=100, kl_start=0.0)
    assert kl_weight_at(cfg, 0) < 0.01
    assert kl_weight_at(cfg, 50) == pytest.approx(0.5)
    assert kl_weight_at(cfg, 100) > 0.99


@pytest.mark.parametrize(
    "changes", [{"objective": "map"}, {"kl_schedule": "cosine"}, {"latent_samples": -1}, {"kl_floor": -0.1}]
)
def test_train_config_rejects_bad_latent_options(changes):
    with pytest.raises(ValueError, match=next(iter(changes))):
        TrainConfig(**changes)


def test_one_way_r2_is_one_for_separated_groups_and_near_zero_for_random_labels():
    rng = np.random.default_rng(0)
    groups = np.repeat([0, 1, 2, 3], 50)
    points = np.stack([groups * 10.0, np.zeros(200)], axis=1) + rng.normal(0, 0.01, (200, 2))
    assert one_way_r2(points, groups) > 0.999
    assert one_way_r2(rng.normal(size=(200, 2)), groups) < 0.1
    assert one_way_r2(np.zeros((5, 2)), np.arange(5)) == 0.0


def test_latent_diagnostics_report_every_quantity():
    model, _ = _model()
    from model.graph import build_batch

    scene = crowd(6, seed=3)
    future = np.stack([a.history[-1] + np.outer(np.arange(1, 13), [0.4, 0.0]) for a in scene.agents])
    batch = build_batch([scene], SMALL, futures=[future])
    out = latent_diagnostics(model, [batch], samples=30, max_rows=4)
    assert out["rows"] == 4
    assert len(out["kl_per_variable"]) == SMALL.latent_variables
    assert 1 <= out["values_with_mass"] <= SMALL.num_latents
    assert out["entropy_p"] <= np.log(SMALL.num_latents) + 1e-4
    assert 0.0 <= out["endpoint_r2"] <= 1.0 and out["mode_spread"] >= 0.0


def _train_on_fork(cfg: TrainConfig, steps: int = 200) -> NHumanModel:
    torch.manual_seed(0)
    train_batch, _ = fork_batch(2048, SMALL, 1)
    model = NHumanModel(SMALL)
    model.state_scale.copy_(state_scale_from([train_batch], SMALL))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    loss_fn = _LossModule(model, cfg)
    for step in range(steps):
        rows = np.sort(np.random.default_rng(step).choice(2048, 128, replace=False))
        optimiser_step(loss_fn, model, opt, train_batch.take(rows), kl_weight_at(cfg, step), cfg.grad_clip)
    return model


FORK_SCHEDULE = {"kl_anneal_steps": 100}


@pytest.mark.parametrize("remedies", [{}, {"input_noise": 0.0}], ids=["default", "kl-floor-alone"])
def test_default_training_puts_each_branch_of_a_fork_on_its_own_latent_values(remedies):
    model = _train_on_fork(TrainConfig(**remedies, **FORK_SCHEDULE))
    report = fork_report(model, fork_batch(128, SMALL, 2)[0])
    assert report["mass_left"] >= 0.3 and report["mass_right"] >= 0.3, report
    assert report["both_branches_covered"] >= 0.95, report


@pytest.mark.parametrize("input_noise", [0.0, 0.5], ids=["no-remedy", "input-noise-alone"])
def test_the_fork_check_fails_on_a_collapsed_training(input_noise):
    """Without the KL floor the latent collapses on this fork (the mixture takes the modes),
    with or without the input noise: why the default takes both."""
    model = _train_on_fork(TrainConfig(kl_floor=0.0, input_noise=input_noise, **FORK_SCHEDULE))
    report = fork_report(model, fork_batch(128, SMALL, 2)[0])
    assert min(report["mass_left"], report["mass_right"]) < 0.3, report


def test_latent_r2_through_the_predictor_is_a_share_for_each_evaluated_agent():
    from pathlib import Path

    from model.inference import ScenePredictor
    from training import data as D
    from training.evaluate import evaluation_snapshots, latent_r2

    model, _ = _model()
    eth = Path(__file__).parent / "data" / "eth_ucy"
    snaps = evaluation_snapshots(D.load_eth_ucy(eth, "eth", "test"), SMALL)
    out = latent_r2(ScenePredictor(model.eval(), SMALL), snaps, samples=40, max_snapshots=3)
    assert 0.0 <= out["latent_endpoint_r2"] <= 1.0
    assert 0.0 <= out["latent_endpoint_r2_chance"] <= 1.0
