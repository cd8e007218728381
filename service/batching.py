"""Dynamic batching across requests: one queue of (item, future), one task that forms
batches, and up to ``concurrency`` model calls at once in worker threads.

Requests that arrive while the model is busy, or within ``max_wait`` of the first one
waiting (that wait is only spent while arrivals come closer together than it), go
through the model in ONE call, up to ``max_rows`` rows x samples; each
request's result (or the call's exception) is fanned back to its own future. Only
requests with the same key (horizon, output mode) share a call; others wait in order
for the next one. Batches start in arrival order; with a concurrency above 1, two calls
may end in either order (the gRPC stream orders its answers itself). The model runs in
worker threads, so the event loop never blocks.

The queue is bounded: `submit` raises `Overloaded` at once when it is full, and
`ShuttingDown` once `close_intake` has been called. A request whose caller gave up
(timeout, deadline, disconnect: its future is cancelled) is dropped before it reaches
the model. All times come from the monotonic clock.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import Callable, Hashable, Sequence
from concurrent.futures import Executor, Future
from dataclasses import dataclass
from typing import Generic, TypeVar

from service.errors import DeadlineExceeded, ModelFailure, Overloaded, ShuttingDown
from service.metrics import Metrics

log = logging.getLogger(__name__)

T = TypeVar("T")  # a work item
R = TypeVar("R")  # its result


@dataclass(frozen=True)
class BatchInfo:
    """How a request was served."""

    size: int  # requests in the model call
    rows: int  # rows x samples in the model call
    queue_s: float  # from submit to the start of the model call
    model_s: float  # duration of the model call


@dataclass(eq=False, repr=False)  # by identity; no repr: deque.remove's error message would print the arrays
class _Pending(Generic[T]):
    item: T
    key: Hashable
    cost: int
    future: asyncio.Future
    enqueued: float
    eager: bool = False  # starts without waiting for companions


class Batcher(Generic[T, R]):
    """Gathers items into calls of ``run(items) -> results`` (one result per item, in order)."""

    def __init__(
        self,
        run: Callable[[list[T]], Sequence[R]],
        executor: Executor,
        *,
        max_rows: int,
        max_wait_s: float,
        max_queue: int,
        enabled: bool = True,
        metrics: Metrics | None = None,
        concurrency: int = 1,
    ) -> None:
        if concurrency < 1:
            raise ValueError(f"concurrency: must be at least 1, got {concurrency}")
        self._run = run
        self._executor = executor  # with at least `concurrency` workers
        self.max_rows = max_rows
        self.max_wait_s = max_wait_s
        self.max_queue = max_queue
        self.enabled = enabled
        self.concurrency = concurrency
        self._metrics = metrics
        self._queue: deque[_Pending[T]] = deque()
        self._arrived = asyncio.Event()
        self._idle = asyncio.Event()
        self._idle.set()
        self._running: set[_Pending[T]] = set()  # items in a model call now
        self._slots = asyncio.Semaphore(concurrency)  # model calls that may start
        # Each call's task, its batch and its work in the executor.
        self._calls: dict[asyncio.Task, tuple[list[_Pending[T]], Future]] = {}
        self._accepting = True
        self._task: asyncio.Task | None = None
        self._last_arrival = -float("inf")
        self._last_gap = float("inf")  # seconds between the last two arrivals

    # Lifecycle ---------------------------------------------------------------------

    def start(self) -> None:
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._loop(), name="nhuman-batcher")

    def close_intake(self) -> None:
        """Refuse new items; queued and running ones still finish."""
        self._accepting = False

    async def wait_idle(self, timeout: float | None = None) -> bool:
        """Wait until nothing is queued or running; False if ``timeout`` seconds passed first."""
        try:
            async with asyncio.timeout(timeout):
                await self._idle.wait()
        except TimeoutError:
            return False
        return True

    async def stop(self) -> None:
        """Fail what is still queued with ShuttingDown and end the task."""
        self._accepting = False
        while self._queue:
            pending = self._queue.popleft()
            if not pending.future.done():
                pending.future.set_exception(ShuttingDown("server is shutting down"))
        for pending in self._running:
            if not pending.future.done():
                pending.future.set_exception(ShuttingDown("server is shutting down"))
        self._update_depth()
        for task in [*([self._task] if self._task is not None else []), *self._calls]:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._task = None

    @property
    def depth(self) -> int:
        return len(self._queue)

    # Submitting ----------------------------------------------------------------------

    async def submit(
        self, item: T, *, key: Hashable, cost: int, timeout: float | None, eager: bool = False
    ) -> tuple[R, BatchInfo]:
        """Queue ``item`` and wait for its result; raises Overloaded, ShuttingDown, DeadlineExceeded.
        ``eager``: a batch it heads starts at once, without waiting ``max_wait`` for companions
        (items queued by then still join it): for a caller that queues all it has together."""
        if not self._accepting:
            raise ShuttingDown("server is shutting down")
        if len(self._queue) >= self.max_queue:
            raise Overloaded(f"server overloaded: {len(self._queue)} requests already waiting; retry later")
        if timeout is not None and timeout <= 0:
            raise DeadlineExceeded("deadline exceeded before the request was queued")
        loop = asyncio.get_running_loop()
        now = time.monotonic()
        self._last_gap, self._last_arrival = now - self._last_arrival, now
        pending = _Pending(item, key, max(1, cost), loop.create_future(), now, eager)
        self._queue.append(pending)
        self._idle.clear()
        self._update_depth()
        self._arrived.set()
        try:
            async with asyncio.timeout(timeout):
                return await pending.future
        except TimeoutError:
            self._forget(pending, "deadline")
            raise DeadlineExceeded(f"no answer within {timeout:.3f} s") from None
        except asyncio.CancelledError:
            self._forget(pending, "cancelled")
            raise

    def _forget(self, pending: _Pending[T], reason: str) -> None:
        """A caller gave up (deadline, disconnect, cancel): free its place in the queue.

        An item still queued never reaches the model (counted in ``nhuman_dropped_requests_total``);
        one already in the model call finishes there and its result is discarded."""
        pending.future.cancel()
        try:
            self._queue.remove(pending)
        except ValueError:
            return
        self._update_depth()
        if self._metrics is not None:
            self._metrics.dropped.labels(reason).inc()

    # The task ----------------------------------------------------------------------

    def _update_depth(self) -> None:
        if self._metrics is not None:
            self._metrics.queue_depth.set(len(self._queue))

    def _drop_abandoned(self) -> None:
        while self._queue and self._queue[0].future.done():
            self._queue.popleft()

    def _same_key_cost(self, key: Hashable) -> int:
        return sum(p.cost for p in self._queue if p.key == key and not p.future.done())

    async def _gather(self) -> list[_Pending[T]]:
        """Wait (size or timeout) and take the next batch off the queue."""
        self._drop_abandoned()
        if not self._queue:
            return []
        head = self._queue[0]
        # Wait for companions only while requests come closer together than the wait: a lone
        # client (one request every few ms) never pays it, busy traffic fills the batch.
        if self.enabled and self._last_gap < self.max_wait_s and not head.eager:
            deadline = head.enqueued + self.max_wait_s
            while self._same_key_cost(head.key) < self.max_rows:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._arrived.clear()
                try:
                    async with asyncio.timeout(left):
                        await self._arrived.wait()
                except TimeoutError:
                    break
            self._drop_abandoned()
            if not self._queue:
                return []
            head = self._queue[0]
        batch: list[_Pending[T]] = []
        rest: deque[_Pending[T]] = deque()
        rows = 0
        full = False
        for pending in self._queue:
            if pending.future.done():
                continue
            fits = not batch or (self.enabled and rows + pending.cost <= self.max_rows)
            if not full and pending.key == head.key and fits:
                batch.append(pending)
                rows += pending.cost
            else:
                if pending.key == head.key:
                    full = True  # keep arrival order within a key
                rest.append(pending)
        self._queue = rest
        self._update_depth()
        return batch

    async def _loop(self) -> None:
        """Wait for work, then for a free slot (meanwhile the queue fills: larger batches),
        then gather a batch and start its call; up to `concurrency` calls run at once."""
        loop = asyncio.get_running_loop()
        while True:
            if not self._queue:
                self._arrived.clear()
                await self._arrived.wait()
            await self._slots.acquire()
            started = False
            try:
                batch = await self._gather()
                batch = [p for p in batch if not p.future.done()]
                if batch:
                    # Into the executor now, not from the call's task: that task's first step
                    # would wait behind every handler the event loop has ready (the answers of
                    # the call that just ended), and the model thread would sit idle meanwhile.
                    try:
                        work = self._executor.submit(self._timed, [p.item for p in batch])
                    except Exception as exc:  # the executor is shut down (RuntimeError), or worse
                        log.exception("model call of %d request(s) could not start", len(batch))
                        self._fail(batch, ModelFailure(f"model call failed: {type(exc).__name__}: {exc}"))
                        continue
                    started = True
                    # The slot is free once the model thread is, before the answers are fanned out.
                    work.add_done_callback(lambda _: self._release_from(loop))
                    self._running.update(batch)  # a drain waits for it from now on
                    call = loop.create_task(self._execute(asyncio.wrap_future(work, loop=loop), batch))
                    self._calls[call] = (batch, work)
                    call.add_done_callback(self._call_done)
            except Exception:  # a bug here must not stop the batcher for good
                log.exception("batcher loop error")
                await asyncio.sleep(0.01)
            finally:
                if not started:
                    self._slots.release()
                    self._check_idle()

    def _release_from(self, loop: asyncio.AbstractEventLoop) -> None:
        """Free a slot from the model thread (or this one) that ended or cancelled a call."""
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody needs the slot
            loop.call_soon_threadsafe(self._slots.release)

    def _check_idle(self) -> None:
        if not self._queue and not self._running:
            self._idle.set()

    def _call_done(self, call: asyncio.Task) -> None:
        """A call's task has ended, however (cancelled by `stop`, even before it first ran):
        its items leave the running set and any still unanswered get an error. (Its slot was
        freed when the model thread finished, or cancelled, the call.)"""
        batch, work = self._calls.pop(call, ([], None))
        if work is not None:
            work.cancel()  # a call cancelled before its task first ran: it must not reach the model
        self._running.difference_update(batch)
        if call.cancelled():
            error: Exception = ShuttingDown("server is shutting down")
        else:
            failure = call.exception()
            if failure is not None:  # _execute answers every error itself: this is a bug
                log.error("batcher call error", exc_info=failure)
            error = ModelFailure(f"model call failed: {type(failure).__name__}")
        self._fail(batch, error)
        self._check_idle()

    def _timed(self, items: list[T]) -> tuple[Sequence[R], float, float]:
        """In the model thread: the results, and when the call started and ended (monotonic)."""
        started = time.monotonic()
        results = self._run(items)
        return results, started, time.monotonic()

    @staticmethod
    def _fail(batch: list[_Pending[T]], error: Exception) -> None:
        for p in batch:
            if not p.future.done():
                p.future.set_exception(error)

    async def _execute(self, work: asyncio.Future, batch: list[_Pending[T]]) -> None:
        """Wait for the model call ``work`` (already in the executor) and fan out its results."""
        rows = sum(p.cost for p in batch)
        try:
            results, started, ended = await work
            if len(results) != len(batch):
                raise RuntimeError(f"model returned {len(results)} results for {len(batch)} requests")
        except Exception as exc:
            log.exception("model call of %d request(s) failed", len(batch))
            self._fail(batch, ModelFailure(f"model call failed: {type(exc).__name__}: {exc}"))
            return
        model_s = ended - started  # in the model thread: not the wait for a thread, nor to fan out after
        if self._metrics is not None:
            self._metrics.batch_size.observe(len(batch))
            self._metrics.batch_rows.observe(rows)
            self._metrics.model_seconds.observe(model_s)
        for p, result in zip(batch, results, strict=True):
            if not p.future.done():
                p.future.set_result((result, BatchInfo(len(batch), rows, started - p.enqueued, model_s)))
