"""A model call's decoder samples split between threads: the same answer, the setting reaches the model.

The TorchScript loop is split here, in Python threads; the C++ loop splits its rows in its
own threads (one `decode_samples` call per model call; tests/test_native_decoder.py tests
its parts). Tests that do not look inside the split run with both decoders."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

import model.inference as inference
from model import native
from model.export import load
from model.inference import MAX_PART_ROWS, MIN_PART_ROWS, Request, decoder_parts
from service.predictor import Predictor, Query, decoder_share
from service.settings import Settings
from tests.scenes import crowd

DECODERS = [
    "torchscript",
    pytest.param("native", marks=pytest.mark.skipif(not native.available(), reason="no C++ compiler here")),
]


def test_split_decoding_gives_the_one_thread_answer_and_replays_exactly(artifact) -> None:
    one, split = load(artifact, decoder="torchscript"), load(artifact, decoder="torchscript")
    split.set_decoder_threads(3)
    requests = [Request(crowd(10, seed=1), num_samples=30, seed=4), Request(crowd(3, seed=2), num_samples=7, seed=5)]
    assert sum(len(r.scene.agents) - 1 for r in requests) * 30 >= 3 * MIN_PART_ROWS  # it does split
    calls: list[str] = []

    def counting(decode, *args):
        calls.append(threading.current_thread().name)
        return decode(*args)

    spy_on_decoder(split, counting)
    a, b, c = one.predict(requests), split.predict(requests), split.predict(requests)
    assert len(calls) == 6  # 3 parts per call, taken by whichever thread is free
    assert any(name.startswith("nhuman-decoder") for name in calls)
    assert_rounding_close_and_replayed(a, b, c)


@pytest.mark.parametrize("decoder", DECODERS)
def test_small_calls_stay_on_one_thread_and_most_likely_splits_like_samples(artifact, decoder, monkeypatch) -> None:
    split = load(artifact, decoder=decoder)
    split.set_decoder_threads(2)
    calls: list[str] = []
    spy_on_decoder(split, lambda decode, *a: calls.append(threading.current_thread().name) or decode(*a))
    splits: list[tuple[int, int]] = []
    choose = native.decoder_parts
    monkeypatch.setattr(native, "decoder_parts", lambda n, t: splits.append(choose(n, t)) or splits[-1])
    split.predict([Request(crowd(2), num_samples=MIN_PART_ROWS - 1, seed=1)])  # under 2 x 64 samples
    split.predict([Request(crowd(10), most_likely=True)])  # 9 people x 25 latent values
    # Either decoder: one call, on the calling thread. The C++ loop gets one thread for the
    # small call, and two for most_likely's 225 decoder rows.
    assert calls == [threading.current_thread().name]
    assert splits == ([] if decoder == "torchscript" else [(1, 1), (2, 2)])


@pytest.mark.skipif(not native.available(), reason="no C++ compiler here")
def test_the_native_loop_gets_the_threads_in_one_call_and_the_one_thread_answer(artifact) -> None:
    """The C++ loop takes the whole call and the thread count; its parts compute every row
    alone, so the split answer is the one-thread answer bit for bit."""
    one, split = load(artifact, decoder="native"), load(artifact, decoder="native")
    split.set_decoder_threads(3)
    requests = [Request(crowd(10, seed=1), num_samples=30, seed=4), Request(crowd(3, seed=2), num_samples=7, seed=5)]
    threads: list[int] = []
    decode = split._native.decode_samples
    split._native.decode_samples = lambda *a, **k: threads.append(k["threads"]) or decode(*a, **k)
    a, b = one.predict(requests), split.predict(requests)
    assert threads == [3]
    for x, y in zip(a, b, strict=True):
        for p, q in zip(x.predictions, y.predictions, strict=True):
            np.testing.assert_array_equal(p.samples, q.samples)
            np.testing.assert_array_equal(p.latent, q.latent)


@pytest.mark.parametrize(
    ("samples", "threads", "expected"),
    [
        (10, 2, (1, 1)),
        (127, 2, (1, 1)),
        (128, 2, (2, 2)),
        (512, 2, (2, 2)),
        (513, 2, (2, 4)),
        (300, 1, (1, 2)),
        (5000, 2, (2, 20)),
        (1000, 3, (3, 6)),
    ],
)
def test_decoder_parts_bound_the_samples_per_thread_and_per_part(samples, threads, expected) -> None:
    assert decoder_parts(samples, threads) == expected
    used, parts = expected
    assert parts % used == 0
    assert used == 1 or samples // used >= MIN_PART_ROWS
    assert -(-samples // parts) <= MAX_PART_ROWS


@pytest.mark.parametrize("threads", [1, 2])
def test_a_large_call_is_decoded_in_parts_with_the_one_part_answer(artifact, threads, monkeypatch) -> None:
    """Over MAX_PART_ROWS samples per thread, a call is decoded part by part (each part fits
    the CPU's cache): the same answer to float rounding, and the same bits again."""
    whole, parted = load(artifact, decoder="torchscript"), load(artifact, decoder="torchscript")
    parted.set_decoder_threads(threads)
    requests = [Request(crowd(10, seed=s), num_samples=40, seed=s) for s in range(2)]
    samples = 40 * sum(len(r.scene.agents) - 1 for r in requests)  # all but the conditioning agent
    _, parts = decoder_parts(samples, threads)
    assert parts > threads  # more than one part per thread
    calls: list[int] = []
    spy_on_decoder(parted, lambda decode, *a: calls.append(a[2].shape[0]) or decode(*a))
    b, c = parted.predict(requests), parted.predict(requests)
    monkeypatch.setattr(native, "MAX_PART_ROWS", 10**6)
    a = whole.predict(requests)  # one part
    assert len(calls) == 2 * parts and max(calls) <= MAX_PART_ROWS
    assert sum(calls) == 2 * samples
    assert_rounding_close_and_replayed(a, b, c)


def test_an_error_in_a_decoder_thread_fails_its_call_and_the_next_call_works(artifact) -> None:
    split = load(artifact, decoder="torchscript")
    split.set_decoder_threads(2)
    request = Request(crowd(10, seed=1), num_samples=60, seed=2)  # 600 samples: 4 parts

    def failing(decode, *args):
        calls.append(threading.current_thread().name)
        if threading.current_thread().name.startswith("nhuman-decoder"):
            raise RuntimeError("decoder thread failed")
        time.sleep(0.05)  # the helper takes a part before this thread takes the second
        return decode(*args)

    calls: list[str] = []
    restore = spy_on_decoder(split, failing)
    with pytest.raises(RuntimeError, match="decoder thread failed"):
        split.predict([request])
    assert len(calls) <= 2  # of 4 parts: none was taken after the failure
    restore()
    [again] = split.predict([request])
    assert len(again.predictions) == 10


def test_decoder_threads_must_be_positive(artifact) -> None:
    with pytest.raises(ValueError, match="decoder_threads: must be at least 1, got 0"):
        load(artifact).set_decoder_threads(0)


def test_the_service_setting_reaches_the_model(artifact) -> None:
    for threads in (1, 2):
        predictor = Predictor(Settings(model=artifact, decoder_threads=threads, warmup=False))
        predictor.load()
        assert predictor.ready, predictor.error
        assert predictor.model.decoder_threads == threads


def assert_rounding_close_and_replayed(reference, first, again) -> None:
    """first agrees with reference to float rounding, with the same latents; again replays first."""
    for x, y, z in zip(reference, first, again, strict=True):
        assert x.edges == y.edges
        for p, q, r in zip(x.predictions, y.predictions, z.predictions, strict=True):
            np.testing.assert_allclose(p.samples, q.samples, rtol=0, atol=1e-5)
            np.testing.assert_array_equal(p.latent, q.latent)
            np.testing.assert_array_equal(q.samples, r.samples)


def spy_on_decoder(predictor, spy):
    """Route the predictor's part decoding through ``spy(decode, *args)``; returns an undo."""
    if predictor.decoder == "native":
        decoder = predictor._native
        decode = decoder.decode_samples
        decoder.decode_samples = lambda *args, **kwargs: spy(lambda *a: decode(*a, **kwargs), *args)
        return lambda: delattr(decoder, "decode_samples")
    network = predictor.network
    decode = network.decode_samples
    predictor.network = _Spy(network, lambda *args: spy(decode, *args))
    return lambda: setattr(predictor, "network", network)


class _Spy:
    """The scripted network, with ``decode_samples`` replaced."""

    def __init__(self, inner, decode_samples) -> None:
        self.inner = inner
        self.decode_samples = decode_samples

    def __getattr__(self, name: str):
        return getattr(self.inner, name)

    def __call__(self, *args):
        return self.inner(*args)


def test_a_torchscript_call_does_not_wait_for_a_helper_queued_behind_another_call(artifact) -> None:
    """Two model calls at once share the TorchScript loop's pool (one helper thread here). Call
    A holds the helper; call B decodes all its parts on its own thread and returns without
    waiting for its queued helper, while A is still held."""
    predictor = load(artifact, decoder="torchscript")
    predictor.set_decoder_threads(2)
    release = threading.Event()
    entered = threading.Semaphore(0)

    def held(decode, *args):
        if args[2].shape[0] > 130:  # a part of call A (10 people x 30 samples in 2 parts; B: x 20)
            entered.release()
            assert release.wait(20)
        return decode(*args)

    spy_on_decoder(predictor, held)
    results: dict[str, object] = {}
    a = threading.Thread(target=lambda: results.update(a=predictor.predict([Request(crowd(10), num_samples=30)])))
    a.start()
    try:
        assert entered.acquire(timeout=10) and entered.acquire(timeout=10)  # A holds its thread and the pool's
        b = threading.Thread(target=lambda: results.update(b=predictor.predict([Request(crowd(10), num_samples=20)])))
        b.start()
        b.join(10)
        assert not b.is_alive() and "b" in results and "a" not in results  # B answered while A is held
    finally:
        release.set()
        a.join(20)
    assert "a" in results


@pytest.mark.parametrize("decoder", DECODERS)
def test_a_call_can_take_fewer_decoder_threads_never_more(artifact, decoder, monkeypatch) -> None:
    """`predict(decoder_threads=n)` caps that call's split at n (and at the predictor's own
    count), with the same answer bit for bit with the C++ loop."""
    predictor = load(artifact, decoder=decoder)
    predictor.set_decoder_threads(2)
    splits: list[int] = []
    choose = native.decoder_parts
    monkeypatch.setattr(native, "decoder_parts", lambda n, t: splits.append(t) or choose(n, t))
    monkeypatch.setattr(inference, "decoder_parts", lambda n, t: splits.append(t) or choose(n, t))  # TorchScript's
    request = [Request(crowd(10, seed=3), num_samples=30, seed=2)]  # 270 samples: it would split
    split = predictor.predict(request)
    one = predictor.predict(request, decoder_threads=1)
    capped = predictor.predict(request, decoder_threads=5)
    assert splits == [2, 1, 2]
    for a, b in ((split, one), (split, capped)):
        for p, q in zip(a[0].predictions, b[0].predictions, strict=True):
            np.testing.assert_array_equal(p.latent, q.latent)
            if decoder == "native":
                np.testing.assert_array_equal(p.samples, q.samples)
            else:
                np.testing.assert_allclose(p.samples, q.samples, rtol=0, atol=1e-5)


def test_decoder_share() -> None:
    assert [decoder_share(2, calls) for calls in (1, 2, 3)] == [2, 1, 1]
    assert [decoder_share(4, calls) for calls in (1, 2, 3, 4, 5)] == [4, 2, 1, 1, 1]
    assert decoder_share(1, 1) == 1


def test_model_calls_running_at_once_share_the_decoder_threads(artifact, monkeypatch) -> None:
    """The service's first call takes all of decoder_threads; one that starts while it runs
    takes its share (1 of 2); once the first has ended, the next takes all again."""
    predictor = Predictor(Settings(model=artifact, decoder_threads=2, warmup=False))
    predictor.load()
    assert predictor.ready, predictor.error
    model = predictor.model
    inside, release = threading.Event(), threading.Event()
    seen: list[int | None] = []
    predict = model.predict

    def holding(requests, **options):
        seen.append(options.get("decoder_threads"))
        if len(seen) == 1:
            inside.set()
            assert release.wait(20)
        return predict(requests, **options)

    monkeypatch.setattr(model, "predict", holding)
    job = predictor.prepare(Query(agents=crowd(4).agents, dt=model.config.dt, seed=1))
    first = threading.Thread(target=predictor._run, args=([job],))
    first.start()
    try:
        assert inside.wait(20)
        predictor._run([job])  # while the first is held
    finally:
        release.set()
        first.join(20)
    predictor._run([job])
    assert seen == [2, 1, 2]
