"""How a person's samples draw z: the inverse CDF of p(z|x), stratified or independent."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from clients import GrpcClient
from model import native
from model.export import load
from model.graph import build_batch
from model.inference import LATENT_SAMPLINGS, Request, ScenePredictor
from model.network import latent_from_uniform
from service.settings import Settings
from service.testing import running_server
from tests.scenes import crowd


def test_the_inverse_cdf_follows_the_joint_values_cdf_in_index_order() -> None:
    """Variable by variable, with u rescaled between them, is one search in the CDF of the
    K_z ** N_K joint values (index order: the first variable is the most significant)."""
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(3, 2, 5, generator=gen) * 2
    log_p = torch.log_softmax(logits, dim=-1)
    digits = torch.tensor([5, 1])
    rows = torch.arange(3).repeat_interleave(400)
    u = torch.rand(rows.shape[0], generator=gen)
    got = latent_from_uniform(logits, rows, u, digits).numpy()
    p = log_p.exp().double().numpy()
    joint = (p[:, 0, :, None] * p[:, 1, None, :]).reshape(3, 25)  # index 5 * z0 + z1
    cdf = np.cumsum(joint, axis=1)
    want = np.array([np.searchsorted(cdf[b], x, side="right") for b, x in zip(rows.numpy(), u.numpy(), strict=True)])
    near_edge = np.abs(cdf[rows.numpy()] - u.numpy()[:, None]).min(axis=1) < 1e-5  # float rounding may differ
    assert (got == want)[~near_edge].all() and (~near_edge).sum() > 1100


def draws(logits: torch.Tensor, u: torch.Tensor, digits: torch.Tensor) -> list[torch.Tensor]:
    """The network's draw, and the C++ op's where it builds."""
    rows = torch.zeros(u.shape[0], dtype=torch.long)
    out = [latent_from_uniform(logits, rows, u, digits)]
    if native.available():  # loads the library
        out.append(torch.ops.nhuman.inverse_cdf_latent(logits, rows, u, digits))
    return out


def test_a_value_of_zero_probability_is_never_drawn() -> None:
    """Not in the middle, not first, and not last where the rounded CDF ends below u (the
    third case's ends at 0.99999982)."""
    u = torch.cat([torch.linspace(0, 1 - 1e-7, 1001), torch.tensor([0.99999988, 0.99999994])])
    cases = {
        (0.0, -1e9, 0.0, -1e9, -1e9): {0, 2},
        (-1e9, 0.0, 0.0, -1e9, -1e9): {1, 2},
        (-5.716589450836182, 0.6995086073875427, -2.3222289085388184, -3.529662609100342, -1e9): {0, 1, 2, 3},
    }
    for row, allowed in cases.items():
        logits = torch.tensor([[row]])
        for got in draws(logits, u, torch.tensor([1])):
            assert set(got.tolist()) == allowed, (row, set(got.tolist()))
        # the second variable of two gets u rescaled (clamped below 1): never its empty value
        pair = torch.tensor([[row, row]])
        for got in draws(pair, u, torch.tensor([5, 1])):
            assert {int(v) // 5 for v in got} <= allowed and {int(v) % 5 for v in got} <= allowed


@pytest.mark.skipif(not native.available(), reason="no C++ compiler here")
def test_the_cpp_draw_is_the_networks_even_on_the_edges_of_the_cdf() -> None:
    """The same kernels for the probabilities, the same float steps after: uniforms placed on
    the CDF's edges (and one float either side) draw the same values in both."""
    gen = torch.Generator().manual_seed(5)
    logits = torch.randn(40, 2, 5, generator=gen) * 3
    cdf = torch.cumsum(torch.log_softmax(logits, -1).exp(), -1)[:, 0]  # (40, 5)
    edges = cdf.reshape(-1)
    u = torch.cat([edges, torch.nextafter(edges, torch.zeros(())), torch.nextafter(edges, torch.ones(()))])
    u = u.clamp(0, 1 - 1e-7)
    rows = torch.arange(40).repeat(5 * 3)
    want = latent_from_uniform(logits, rows, u, torch.tensor([5, 1]))
    got = torch.ops.nhuman.inverse_cdf_latent(logits, rows, u, torch.tensor([5, 1]))
    assert torch.equal(got, want)


def latent_uniforms(predictor: ScenePredictor, scene, samples: int, seed: int) -> np.ndarray:
    """The latent uniforms of every agent's samples, (agents, samples)."""
    batch = build_batch([scene], predictor.config)
    per_row = np.full(batch.num_rows, samples, dtype=np.int64)
    _, u, _, _ = predictor._noise([Request(scene, num_samples=samples, seed=seed)], batch, per_row, 12)
    return u.numpy().reshape(batch.num_rows, samples)


def test_stratified_uniforms_take_one_stratum_each_in_a_random_order(artifact) -> None:
    """Every agent's N uniforms fill the N strata of [0, 1) once each; which sample gets which
    stratum is random, so each sample on its own is uniform (a draw from the model)."""
    stratified = load(artifact)
    assert stratified.latent_sampling == "stratified"
    scene = crowd(4, seed=1)
    firsts = []
    for seed in range(600):
        u = latent_uniforms(stratified, scene, 20, seed)
        assert (np.sort(np.floor(u * 20), axis=1) == np.arange(20)).all()
        firsts.append(u[:, 0])
    first = np.concatenate(firsts)  # sample 0 of 3 agents x 600 seeds
    counts = np.histogram(first, bins=10, range=(0, 1))[0]
    expected = first.size / 10
    assert (np.abs(counts - expected) < 4 * np.sqrt(expected)).all(), counts
    independent = load(artifact)
    independent.latent_sampling = "independent"
    u = latent_uniforms(independent, scene, 20, 0)
    assert not (np.sort(np.floor(u * 20), axis=1) == np.arange(20)).all()


def counts_against_prior(predictor: ScenePredictor, scene, samples: int, seed: int) -> np.ndarray:
    """Per agent, the largest |count of a latent value - samples * p(z|x)|."""
    batch = build_batch([scene], predictor.config)
    inputs = batch.network_inputs()
    net = predictor.network
    with torch.inference_mode():
        prior = net.joint_log_prior(net.prior_logits(net.encode(*inputs), inputs[5])).exp().numpy()
    [answer] = predictor.predict([Request(scene, num_samples=samples, seed=seed)])
    ids = [a.id for a in scene.agents]
    gaps = []
    for p in answer.predictions:
        row = int(np.nonzero(batch.row_agent == ids.index(p.agent_id))[0][0])
        counts = np.bincount(np.asarray(p.latent), minlength=prior.shape[1])
        gaps.append(np.abs(counts - samples * prior[row]).max())
    return np.array(gaps)


DECODERS = [
    "torchscript",
    pytest.param("native", marks=pytest.mark.skipif(not native.available(), reason="no C++ compiler here")),
]


@pytest.mark.parametrize("decoder", DECODERS)
def test_stratified_samples_hold_each_latent_value_in_proportion_to_the_prior(artifact, decoder) -> None:
    """An interval of the CDF of width p holds N * p strata, and at most one partial one at each
    end: a count off by less than 2 always; independent draws stray further."""
    predictor = load(artifact, decoder=decoder)
    scene = crowd(8, seed=2)
    for seed in range(5):
        assert (counts_against_prior(predictor, scene, 40, seed) < 2).all()
    predictor.latent_sampling = "independent"
    assert max(counts_against_prior(predictor, scene, 40, seed).max() for seed in range(5)) > 2


@pytest.mark.parametrize("decoder", DECODERS)
def test_both_samplings_give_a_scene_the_same_answer_alone_or_batched(artifact, decoder) -> None:
    for sampling in LATENT_SAMPLINGS:
        predictor = load(artifact, decoder=decoder)
        predictor.latent_sampling = sampling
        a, b = Request(crowd(5, seed=3), num_samples=12, seed=7), Request(crowd(3, seed=4), num_samples=9, seed=8)
        [alone] = predictor.predict([a])
        together = predictor.predict([b, a])[1]
        for x, y in zip(alone.predictions, together.predictions, strict=True):
            assert np.array_equal(x.latent, y.latent)
            np.testing.assert_allclose(x.samples, y.samples, rtol=0, atol=1e-5)


def test_an_unknown_sampling_is_refused(artifact) -> None:
    predictor = load(artifact)
    with pytest.raises(ValueError, match="latent_sampling: 'sorted' is not one of"):
        ScenePredictor(predictor.network, predictor.config, latent_sampling="sorted")
    with pytest.raises(ValueError, match="latent_sampling: 'sorted' is not one of"):
        predictor.latent_sampling = "sorted"
    assert predictor.latent_sampling == "stratified"


def test_the_setting_reaches_the_served_model_and_get_model_says(artifact) -> None:
    import httpx

    settings = Settings(host="127.0.0.1", http_port=0, grpc_port=0, model=artifact, warmup=False)
    for sampling in LATENT_SAMPLINGS:
        with running_server(settings.model_copy(update={"latent_sampling": sampling})) as server:
            assert httpx.get(f"{server.http_url}/model").json()["latent_sampling"] == sampling
            assert server.predictor.model.latent_sampling == sampling
            with GrpcClient(server.grpc_target) as grpc_client:
                assert grpc_client.model().latent_sampling == sampling
