"""A model call's decoder samples split between threads: the same answer, the setting reaches the model."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from model.export import load
from model.inference import MIN_PART_ROWS, Request
from service.predictor import Predictor
from service.settings import Settings
from tests.scenes import crowd


def test_split_decoding_gives_the_one_thread_answer_and_replays_exactly(artifact) -> None:
    one, split = load(artifact), load(artifact)
    split.set_decoder_threads(3)
    requests = [Request(crowd(10, seed=1), num_samples=30, seed=4), Request(crowd(3, seed=2), num_samples=7, seed=5)]
    assert sum(len(r.scene.agents) - 1 for r in requests) * 30 >= 3 * MIN_PART_ROWS  # it does split
    calls: list[str] = []
    decode = split.network.decode_samples

    def counting(*args):
        calls.append(threading.current_thread().name)
        return decode(*args)

    split.network = _Spy(split.network, counting)
    a, b, c = one.predict(requests), split.predict(requests), split.predict(requests)
    assert len(calls) == 6 and sum(name.startswith("nhuman-decoder") for name in calls) == 4
    for x, y, z in zip(a, b, c, strict=True):
        assert x.edges == y.edges
        for p, q, r in zip(x.predictions, y.predictions, z.predictions, strict=True):
            np.testing.assert_allclose(p.samples, q.samples, rtol=0, atol=1e-5)
            np.testing.assert_array_equal(p.latent, q.latent)
            np.testing.assert_array_equal(q.samples, r.samples)


def test_small_calls_and_most_likely_stay_on_one_thread(artifact) -> None:
    split = load(artifact)
    split.set_decoder_threads(2)
    calls: list[str] = []
    split.network = _Spy(split.network, lambda *a: calls.append("split") or split.network.inner.decode_samples(*a))
    split.predict([Request(crowd(2), num_samples=MIN_PART_ROWS - 1, seed=1)])  # under 2 x 64 samples
    split.predict([Request(crowd(10), most_likely=True)])
    assert calls == []


def test_decoder_threads_must_be_positive(artifact) -> None:
    with pytest.raises(ValueError, match="decoder_threads: must be at least 1, got 0"):
        load(artifact).set_decoder_threads(0)


def test_the_service_setting_reaches_the_model(artifact) -> None:
    for threads in (1, 2):
        predictor = Predictor(Settings(model=artifact, decoder_threads=threads, warmup=False))
        predictor.load()
        assert predictor.ready, predictor.error
        assert predictor.model.decoder_threads == threads


class _Spy:
    """The scripted network, with ``decode_samples`` replaced."""

    def __init__(self, inner, decode_samples) -> None:
        self.inner = inner
        self.decode_samples = decode_samples

    def __getattr__(self, name: str):
        return getattr(self.inner, name)

    def __call__(self, *args):
        return self.inner(*args)
