"""The batcher on its own, with a fake model at its seam (the `run` callable)."""

from __future__ import annotations

import asyncio
import threading
from concurrent.futures import ThreadPoolExecutor

import pytest

from service.batching import Batcher
from service.errors import DeadlineExceeded, ModelFailure, Overloaded, ShuttingDown


class FakeModel:
    """Records each call; answers item -> item * 10; optionally blocks or fails."""

    def __init__(self) -> None:
        self.calls: list[list[int]] = []
        self.gate = threading.Event()
        self.gate.set()
        self.fail = False

    def __call__(self, items: list[int]) -> list[int]:
        self.gate.wait(10)
        self.calls.append(list(items))
        if self.fail:
            raise RuntimeError("boom")
        return [i * 10 for i in items]


def run(coroutine):
    return asyncio.run(asyncio.wait_for(coroutine, 20))


def make(model: FakeModel, **options) -> tuple[Batcher, ThreadPoolExecutor]:
    executor = ThreadPoolExecutor(1)
    values = {"max_rows": 100, "max_wait_s": 0.05, "max_queue": 100, **options}
    return Batcher(model, executor, **values), executor


def test_concurrent_items_share_one_call_and_get_their_own_results() -> None:
    model = FakeModel()

    async def main() -> list:
        batcher, executor = make(model)
        batcher.start()
        out = await asyncio.gather(*(batcher.submit(i, key="k", cost=1, timeout=5) for i in range(5)))
        await batcher.stop()
        executor.shutdown()
        return out

    out = run(main())
    assert [r for r, _ in out] == [0, 10, 20, 30, 40]
    assert model.calls == [[0, 1, 2, 3, 4]]
    assert all(info.size == 5 for _, info in out)


def test_eager_items_queued_together_start_at_once_in_one_call_others_wait_for_companions() -> None:
    model = FakeModel()

    async def main(eager: bool) -> list:
        batcher, executor = make(model, max_wait_s=1.0)
        batcher.start()
        out = await asyncio.gather(*(batcher.submit(i, key="k", cost=1, timeout=5, eager=eager) for i in range(3)))
        await batcher.stop()
        executor.shutdown()
        return out

    eager = run(main(True))
    assert model.calls == [[0, 1, 2]] and all(info.size == 3 for _, info in eager)
    assert max(info.queue_s for _, info in eager) < 0.5  # no wait for companions
    patient = run(main(False))
    assert model.calls[1:] == [[0, 1, 2]]
    assert min(info.queue_s for _, info in patient) >= 0.9  # arrivals close together: it waits max_wait


def test_a_batch_never_exceeds_max_rows_and_keeps_arrival_order() -> None:
    model = FakeModel()

    async def main() -> None:
        batcher, executor = make(model, max_rows=10)
        batcher.start()
        await asyncio.gather(*(batcher.submit(i, key="k", cost=4, timeout=5) for i in range(5)))
        await batcher.stop()
        executor.shutdown()

    run(main())
    assert model.calls == [[0, 1], [2, 3], [4]]


def test_items_with_different_keys_never_share_a_call() -> None:
    model = FakeModel()

    async def main() -> None:
        batcher, executor = make(model)
        batcher.start()
        keys = ["a", "b", "a", "b"]
        await asyncio.gather(*(batcher.submit(i, key=k, cost=1, timeout=5) for i, k in enumerate(keys)))
        await batcher.stop()
        executor.shutdown()

    run(main())
    assert sorted(model.calls) == [[0, 2], [1, 3]]


def test_disabled_batching_runs_one_item_per_call() -> None:
    model = FakeModel()

    async def main() -> None:
        batcher, executor = make(model, enabled=False)
        batcher.start()
        await asyncio.gather(*(batcher.submit(i, key="k", cost=1, timeout=5) for i in range(3)))
        await batcher.stop()
        executor.shutdown()

    run(main())
    assert model.calls == [[0], [1], [2]]


def test_a_full_queue_refuses_at_once_and_a_timeout_drops_the_item() -> None:
    model = FakeModel()
    model.gate.clear()

    async def main() -> None:
        batcher, executor = make(model, max_queue=2, max_wait_s=0.0)
        batcher.start()
        first = asyncio.ensure_future(batcher.submit(0, key="k", cost=1, timeout=5))
        while not batcher._running:  # the model holds item 0
            await asyncio.sleep(0.001)
        queued = [asyncio.ensure_future(batcher.submit(i, key="k", cost=1, timeout=5)) for i in (1, 2)]
        await asyncio.sleep(0.01)
        with pytest.raises(Overloaded):
            await batcher.submit(3, key="k", cost=1, timeout=5)
        queued[0].cancel()  # a caller gives up (disconnect): its item never reaches the model
        await asyncio.sleep(0.01)
        assert batcher.depth == 1  # and its place in the queue is free at once
        with pytest.raises(DeadlineExceeded):
            await batcher.submit(4, key="k", cost=1, timeout=0.0)
        model.gate.set()
        assert (await first)[0] == 0
        assert (await queued[1])[0] == 20
        assert await batcher.wait_idle(5)
        await batcher.stop()
        executor.shutdown()

    run(main())
    assert [0] in model.calls and all(1 not in c for c in model.calls)


def test_a_failing_call_fails_its_items_only_and_the_next_call_works() -> None:
    model = FakeModel()

    async def main() -> None:
        batcher, executor = make(model)
        batcher.start()
        model.fail = True
        with pytest.raises(ModelFailure, match="boom"):
            await batcher.submit(1, key="k", cost=1, timeout=5)
        model.fail = False
        assert (await batcher.submit(2, key="k", cost=1, timeout=5))[0] == 20
        batcher.close_intake()
        with pytest.raises(ShuttingDown):
            await batcher.submit(3, key="k", cost=1, timeout=5)
        await batcher.stop()
        executor.shutdown()

    run(main())


def test_a_cancelled_item_anywhere_in_the_queue_is_dropped_even_if_items_compare_badly() -> None:
    """Items are removed by identity: real ones (requests with numpy arrays) cannot be compared
    by value, and the queue once kept every cancelled item that was not at its head."""
    import numpy as np

    class Arrays:  # compares like a dataclass holding numpy arrays: `==` is ambiguous
        def __init__(self, n: int) -> None:
            self.n, self.values = n, np.arange(3) + n

        def __eq__(self, other: object) -> bool:
            return bool(self.values == other.values)  # ValueError for arrays of 3

    model = FakeModel()
    seen: list[list[int]] = []

    def call(items: list[Arrays]) -> list[int]:
        seen.append([i.n for i in items])
        return model([i.n for i in items])

    async def main() -> None:
        executor = ThreadPoolExecutor(1)
        batcher = Batcher(call, executor, max_rows=1, max_wait_s=0.0, max_queue=100)
        batcher.start()
        model.gate.clear()  # the first call holds the model; the others queue behind it
        first = asyncio.ensure_future(batcher.submit(Arrays(0), key="k", cost=1, timeout=10))
        while not seen:
            await asyncio.sleep(0.001)
        queued = [asyncio.ensure_future(batcher.submit(Arrays(n), key="k", cost=1, timeout=10)) for n in (1, 2, 3)]
        await asyncio.sleep(0.01)
        assert batcher.depth == 3
        queued[1].cancel()  # not at the head
        queued[2].cancel()  # the tail
        await asyncio.sleep(0.01)
        assert batcher.depth == 1
        model.gate.set()
        assert (await first)[0] == 0 and (await queued[0])[0] == 10
        await batcher.stop()
        executor.shutdown()

    run(main())
    assert seen == [[0], [1]]  # 2 and 3 never reached the model


def test_an_item_given_up_in_the_model_call_is_never_printed() -> None:
    """A caller that gives up while its item is in the model call (no longer queued) costs
    nothing: the queue's "not in deque" error would format the item, and printing a request's
    numpy arrays takes milliseconds of the event loop (a burst of disconnects, one each)."""
    printed: list[int] = []

    class Loud:
        def __init__(self, n: int) -> None:
            self.n = n

        def __repr__(self) -> str:
            printed.append(self.n)
            return f"Loud({self.n})"

    model = FakeModel()

    async def main() -> None:
        executor = ThreadPoolExecutor(1)
        batcher = Batcher(lambda items: model([i.n for i in items]), executor, max_rows=1, max_wait_s=0.0, max_queue=9)
        batcher.start()
        model.gate.clear()
        waiting = asyncio.ensure_future(batcher.submit(Loud(7), key="k", cost=1, timeout=10))
        while not model.calls and batcher.depth:
            await asyncio.sleep(0.001)
        await asyncio.sleep(0.01)
        assert batcher.depth == 0  # in the call, not queued
        waiting.cancel()
        with pytest.raises(asyncio.CancelledError):
            await waiting
        model.gate.set()
        await batcher.stop()
        executor.shutdown()

    run(main())
    assert printed == []


class SlotModel:
    """Counts the calls inside it at once; each waits for ``gate``."""

    def __init__(self) -> None:
        self.gate = threading.Event()
        self.lock = threading.Lock()
        self.inside = 0
        self.most_inside = 0
        self.calls: list[list[int]] = []

    def __call__(self, items: list[int]) -> list[int]:
        with self.lock:
            self.inside += 1
            self.most_inside = max(self.most_inside, self.inside)
            self.calls.append(list(items))
        try:
            self.gate.wait(10)
            return [i * 10 for i in items]
        finally:
            with self.lock:
                self.inside -= 1


def test_concurrency_runs_that_many_calls_at_once_and_the_queue_batches_behind_them() -> None:
    """Two slots: items 0 and 1 each take one (their calls both run), 2-4 queue behind them
    and, when a slot frees, go as one batch; idle only once every call has ended."""
    model = SlotModel()

    async def main() -> list:
        executor = ThreadPoolExecutor(2)
        batcher = Batcher(model, executor, max_rows=100, max_wait_s=0.0, max_queue=100, concurrency=2)
        batcher.start()
        first = [asyncio.ensure_future(batcher.submit(i, key="k", cost=1, timeout=10)) for i in (0,)]
        while model.inside < 1:
            await asyncio.sleep(0.001)
        first.append(asyncio.ensure_future(batcher.submit(1, key="k", cost=1, timeout=10)))
        while model.inside < 2:
            await asyncio.sleep(0.001)
        rest = [asyncio.ensure_future(batcher.submit(i, key="k", cost=1, timeout=10)) for i in (2, 3, 4)]
        await asyncio.sleep(0.02)
        assert batcher.depth == 3 and model.inside == 2  # both slots taken: the rest wait
        assert not await batcher.wait_idle(0.01)
        model.gate.set()
        out = await asyncio.gather(*first, *rest)
        assert await batcher.wait_idle(5)
        await batcher.stop()
        executor.shutdown()
        return out

    out = run(main())
    assert [r for r, _ in out] == [0, 10, 20, 30, 40]
    assert model.most_inside == 2
    assert model.calls == [[0], [1], [2, 3, 4]]


def test_stop_fails_every_running_call_and_concurrency_must_be_positive() -> None:
    model = SlotModel()

    async def main() -> None:
        executor = ThreadPoolExecutor(2)
        batcher = Batcher(model, executor, max_rows=1, max_wait_s=0.0, max_queue=100, concurrency=2)
        batcher.start()
        items = [asyncio.ensure_future(batcher.submit(i, key="k", cost=1, timeout=10)) for i in range(3)]
        while model.inside < 2:
            await asyncio.sleep(0.001)
        await batcher.stop()
        for item in items:  # two in the model, one queued: all told the server is going
            with pytest.raises(ShuttingDown):
                await item
        model.gate.set()
        executor.shutdown()

    run(main())
    with pytest.raises(ValueError, match="concurrency: must be at least 1, got 0"):
        Batcher(model, ThreadPoolExecutor(1), max_rows=1, max_wait_s=0.0, max_queue=1, concurrency=0)


def test_a_call_counts_as_running_from_its_start_and_stop_answers_it_whenever_it_comes() -> None:
    """A batch is running (a drain waits for it) from the moment its call is handed to the
    executor, before a model thread takes it; `stop` then answers its items, whether the
    call is inside the model or still waiting for a thread, and each slot is free once its
    thread is (or the waiting call is cancelled)."""
    model = SlotModel()

    async def main() -> None:
        executor = ThreadPoolExecutor(1)  # the second call waits for the first's thread
        batcher = Batcher(model, executor, max_rows=1, max_wait_s=0.0, max_queue=100, concurrency=2)
        batcher.start()
        items = [asyncio.ensure_future(batcher.submit(i, key="k", cost=1, timeout=10)) for i in range(2)]
        while model.inside < 1 or len(batcher._calls) < 2:
            await asyncio.sleep(0.001)
        assert len(batcher._running) == 2 and batcher.depth == 0
        assert not await batcher.wait_idle(0.02)  # the call not yet in the model counts
        await batcher.stop()
        for item in items:
            with pytest.raises(ShuttingDown):
                await item
        assert not batcher._calls and not batcher._running
        await asyncio.sleep(0.01)
        assert batcher._slots._value == 1  # the cancelled call's slot; the other thread is still busy
        model.gate.set()
        for _ in range(500):
            if batcher._slots._value == 2:
                break
            await asyncio.sleep(0.001)
        assert batcher._slots._value == 2
        executor.shutdown()

    run(main())
    assert model.calls == [[0]]  # item 1 never reached the model


def test_the_next_call_starts_before_the_answers_of_the_last_are_handed_out() -> None:
    """A model thread that ends a call takes the next batch at once: the next call is in the
    executor before the first caller of the ended call runs again (under load, that caller
    and its companions' handlers would otherwise all run first while the thread waits)."""
    seen: list[bool] = []

    async def main() -> None:
        executor = ThreadPoolExecutor(1)
        batcher = Batcher(lambda items: items, executor, max_rows=1, max_wait_s=0.0, max_queue=10, concurrency=1)
        batcher.start()

        async def first() -> None:
            await batcher.submit(0, key="k", cost=1, timeout=10)
            seen.append(any(batch[0].item == 1 for batch, _ in batcher._calls.values()))

        await asyncio.gather(first(), batcher.submit(1, key="k", cost=1, timeout=10))
        await batcher.stop()
        executor.shutdown()

    run(main())
    assert seen == [True]


def test_model_time_is_the_model_threads_not_the_wait_for_the_event_loop_after_it() -> None:
    """BatchInfo.model_s (and the model_seconds metric) times the call in its thread: an event
    loop that is busy when the call ends adds to the caller's wait, not to the model's time."""
    import time

    def model(items: list[int]) -> list[int]:
        time.sleep(0.02)
        return items

    async def main() -> tuple[float, float]:
        executor = ThreadPoolExecutor(1)
        batcher = Batcher(model, executor, max_rows=1, max_wait_s=0.0, max_queue=10)
        batcher.start()
        started = time.monotonic()
        pending = asyncio.ensure_future(batcher.submit(1, key="k", cost=1, timeout=10))
        await asyncio.sleep(0.005)  # the call is in the model thread
        time.sleep(0.2)  # the event loop blocked past the call's end
        _, info = await pending
        waited = time.monotonic() - started
        await batcher.stop()
        executor.shutdown()
        return info.model_s, waited

    model_s, waited = run(main())
    assert 0.015 < model_s < 0.1 and waited >= 0.2


def test_a_call_that_cannot_start_fails_its_items_and_frees_its_slot() -> None:
    """The executor refuses the call (shut down): its items get ModelFailure at once, the slot
    is free again and the batcher goes on (idle, nothing left waiting)."""

    async def main() -> None:
        executor = ThreadPoolExecutor(1)
        executor.shutdown()
        batcher = Batcher(lambda items: items, executor, max_rows=1, max_wait_s=0.0, max_queue=10, concurrency=1)
        batcher.start()
        with pytest.raises(ModelFailure, match="model call failed: RuntimeError"):
            await batcher.submit(1, key="k", cost=1, timeout=10)
        assert await batcher.wait_idle(1.0)
        assert batcher._slots._value == 1 and not batcher._calls and not batcher._running
        await batcher.stop()

    run(main())
