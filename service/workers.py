"""`nhuman serve` as several worker processes on the same two ports.

One Python process serves at most one core's worth of Python: its event loop (parsing,
validation, encoding) and the model's Python parts take turns under the GIL, so at 32
clients a single process leaves the second core partly idle. Each worker here is a whole
`Server` (both transports, its own predictor and batcher) listening with SO_REUSEPORT on
the same ports, and the kernel spreads new connections between them
(benchmarks/results/*/serving.md). A connection, and so a stream, stays with one worker.
The workers count their model calls in one shared array, so that a call's decoder threads
are its share of all the calls running on the machine (`service.predictor.decoder_share`): a
lone request still gets them all.

The supervisor (the process `nhuman serve` started) checks that nobody holds the ports,
reserves them (bound, never listening, so no connection lands on it), spawns the workers,
prints the serving line once every worker listens, restarts a worker that dies (with a
growing delay while replacements keep dying), and on SIGTERM passes the signal on and waits
for the workers' graceful drains. A worker listens only once its model is loaded (or has
failed to load: then it stays up and not ready, as a single process does), so a connection
never reaches a worker that is still loading. A worker of the first set that dies before it
listens stops the whole server (the same failure would repeat). Each worker watches its
supervisor and drains if it disappears. ``GET /metrics`` from any worker sums all of them
(prometheus_client's multiprocess mode).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import multiprocessing
import multiprocessing.connection
import os
import shutil
import signal
import socket
import sys
import tempfile
import time
from dataclasses import dataclass
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Any

from service.settings import Settings
from service.sockets import serving_line, tcp_socket

log = logging.getLogger(__name__)

MAX_AUTO_WORKERS = 4  # each worker holds its own torch and model (about 300 MB)
RESTART_DELAY_S = (1.0, 30.0)  # first and longest wait before a replacement
_CGROUP = Path("/sys/fs/cgroup")
_MULTIPROC = "PROMETHEUS_MULTIPROC_DIR"


def _quota(folder: Path) -> float | None:
    """CPUs a cgroup folder's quota allows (v2 ``cpu.max``, v1 ``cpu.cfs_*``), None if unlimited."""
    with contextlib.suppress(OSError, ValueError):
        limit, period = (folder / "cpu.max").read_text().split()[:2]
        return None if limit == "max" else int(limit) / int(period)
    with contextlib.suppress(OSError, ValueError):
        limit_us = int((folder / "cpu" / "cpu.cfs_quota_us").read_text())
        period_us = int((folder / "cpu" / "cpu.cfs_period_us").read_text())
        return limit_us / period_us if limit_us > 0 else None
    return None


def usable_cpus(cgroup: Path = _CGROUP, own: Path = Path("/proc/self/cgroup")) -> int:
    """CPUs this process may run on: its affinity, lowered by the tightest CPU quota of the
    cgroup mount's root (a container's limit) and of this process's own cgroup and its
    parents (a systemd ``CPUQuota``), rounded up."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    folders = [cgroup]
    with contextlib.suppress(OSError):
        for line in own.read_text().splitlines():
            if line.startswith("0::/"):  # cgroup v2: this process's path under the mount
                path = cgroup / line[4:].strip()
                folders += [path, *[p for p in path.parents if p.is_relative_to(cgroup) and p != cgroup]]
    quotas = [q for q in map(_quota, folders) if q is not None]
    if quotas:
        cpus = min(cpus, max(1, math.ceil(min(quotas))))
    return max(1, cpus)


def worker_count(settings: Settings, *, platform: str = sys.platform, cpus: int | None = None) -> int:
    """The workers `nhuman serve` starts; raises ValueError for several off Linux, where
    SO_REUSEPORT does not spread connections."""
    if settings.workers == 0:
        return 1 if platform != "linux" else min(MAX_AUTO_WORKERS, cpus or usable_cpus())
    if settings.workers > 1 and platform != "linux":
        raise ValueError(f"workers: {settings.workers} needs Linux (SO_REUSEPORT); set 1 on {platform}")
    return settings.workers


def reserve_port(host: str, port: int) -> socket.socket:
    """A socket bound to ``(host, port)`` with SO_REUSEPORT and not listening: it holds the
    port (0: a free one) for the workers' own listening sockets. A port another socket holds
    is refused, even one with SO_REUSEPORT (another server of the same user would share it):
    a plain bind first, given up at once, says whether anyone does."""
    if port != 0:
        tcp_socket(host, port).close()
    return tcp_socket(host, port, reuse_port=True)


# The worker ---------------------------------------------------------------------------


def _worker_main(settings: Settings, index: int, events: Any, calls: Any, metrics_dir: str, supervisor: int) -> None:
    """A spawned worker: a whole server on the reserved ports, reporting to the supervisor.
    ``events``: this worker's own pipe to the supervisor (no lock shared with the others: a
    worker killed while it writes cannot block them); ``calls``: the shared count of model
    calls running, a slot per worker (`service.predictor.CallCount`); ``metrics_dir``: where
    every worker's metrics go."""
    # SIGTERM from the supervisor stops a worker; a terminal's Ctrl-C is the supervisor's, which
    # spawned this one with SIGINT blocked (a Ctrl-C during the spawn waits here, ignored).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s %(levelname)s %(name)s [worker {index}]: %(message)s")
    try:
        asyncio.run(_serve_worker(settings, index, events, calls, metrics_dir, supervisor))
    except Exception as exc:  # the supervisor logs it (and stops the server if it never listened)
        events.send(("died", f"{type(exc).__name__}: {exc}"))
        raise SystemExit(1) from None


async def _serve_worker(
    settings: Settings, index: int, events: Any, calls: Any, metrics_dir: str, supervisor: int
) -> None:
    from service.cli import freeze_heap
    from service.metrics import Metrics
    from service.predictor import CallCount, Predictor
    from service.server import Server

    metrics = Metrics(multiprocess_dir=metrics_dir)
    predictor = Predictor(settings, before_ready=freeze_heap, metrics=metrics, calls=CallCount(calls, index))
    server = Server(settings, predictor, reuse_port=True)
    loop = asyncio.get_running_loop()
    stop_early = asyncio.Event()
    loop.add_signal_handler(signal.SIGTERM, stop_early.set)
    # Listen only once loaded: the kernel hands a worker no connection before it can answer.
    await predictor.start()
    loading = asyncio.ensure_future(predictor.wait_loaded())
    stopped = asyncio.ensure_future(stop_early.wait())
    await asyncio.wait((loading, stopped), return_when=asyncio.FIRST_COMPLETED)
    if stop_early.is_set():  # SIGTERM came while it loaded
        await predictor.stop()
        return
    stopped.cancel()
    await server.start()
    loop.add_signal_handler(signal.SIGTERM, server.request_shutdown)
    if stop_early.is_set():  # SIGTERM came while it started listening
        server.request_shutdown()
    events.send(("listening", os.getpid()))

    async def watch_supervisor() -> None:
        while os.getppid() == supervisor:
            await asyncio.sleep(0.5)
        log.warning("nhuman: the supervisor is gone; draining")
        server.request_shutdown()

    watch = loop.create_task(watch_supervisor())
    await server.wait()
    watch.cancel()
    # Drained: a later SIGTERM (a `kill` of every process) must not meet the closing loop.
    loop.remove_signal_handler(signal.SIGTERM)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


# The supervisor -----------------------------------------------------------------------


@dataclass
class _Worker:
    process: BaseProcess
    events: Any  # the reading end of its pipe
    first: bool  # of the first set, not a replacement
    listening: bool = False
    signalled: bool = False  # sent SIGTERM
    gone: bool = False  # dead and counted as such


class Supervisor:
    def __init__(self, settings: Settings, count: int) -> None:
        self.count = count
        self._sockets = [reserve_port(settings.host, port) for port in (settings.http_port, settings.grpc_port)]
        self.http_port, self.grpc_port = (s.getsockname()[1] for s in self._sockets)
        update: dict[str, Any] = {"http_port": self.http_port, "grpc_port": self.grpc_port}
        if "model_concurrency" not in settings.model_fields_set:
            # One model call at a time in each worker: the other workers' calls keep the cores
            # busy while this one's Python part runs, and its batches stay larger.
            update["model_concurrency"] = 1
        self.settings = settings.model_copy(update=update)
        self._context = multiprocessing.get_context("spawn")  # not fork: torch's threads
        # Model calls running, a slot per worker, each written by its worker alone: no lock,
        # so a worker killed at any moment cannot leave one held.
        self._calls = self._context.RawArray("i", count)
        self._workers: dict[int, _Worker] = {}
        self._restart_at: dict[int, float] = {}  # index -> when its replacement starts
        self._deaths = [0] * count  # per index: replacements that died in a row before listening
        self._stopping = False
        self._announced = False
        self._metrics_dir = ""

    def _spawn(self, index: int, first: bool) -> None:
        reader, writer = self._context.Pipe(duplex=False)
        process = self._context.Process(
            target=_worker_main,
            args=(self.settings, index, writer, self._calls, self._metrics_dir, os.getpid()),
            name=f"nhuman-worker-{index}",
        )
        # Read by prometheus_client when the worker imports it: multiprocess mode. Set for the
        # spawn only (the child copies the environment), not for this process. SIGINT blocked:
        # the child inherits the mask, and ignores a Ctrl-C that comes while it starts.
        before = os.environ.get(_MULTIPROC)
        os.environ[_MULTIPROC] = self._metrics_dir
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            process.start()
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
            if before is None:
                del os.environ[_MULTIPROC]
            else:
                os.environ[_MULTIPROC] = before
            writer.close()  # the child's copy stays open: the pipe ends when the child does
        self._workers[index] = _Worker(process, reader, first)

    def stop(self, signum: int = signal.SIGTERM, frame: Any = None) -> None:
        """Signal handler: pass SIGTERM on to every worker (once); `run` then waits for them."""
        self._stopping = True
        for worker in self._workers.values():
            if worker.process.is_alive() and not worker.signalled:
                worker.signalled = True
                with contextlib.suppress(ProcessLookupError):
                    os.kill(worker.process.pid, signal.SIGTERM)

    def run(self) -> int:
        """Serve until SIGTERM or SIGINT (-> 0), or until a worker of the first set dies before
        it listens (-> 1)."""
        signal.signal(signal.SIGTERM, self.stop)
        signal.signal(signal.SIGINT, self.stop)
        self._metrics_dir = tempfile.mkdtemp(prefix="nhuman-metrics-")
        try:
            for index in range(self.count):
                self._spawn(index, first=True)
            return self._supervise()
        finally:
            self._wait_all()  # also after a failed spawn: the workers started go too
            for sock in self._sockets:
                sock.close()
            shutil.rmtree(self._metrics_dir, ignore_errors=True)

    def _supervise(self) -> int:
        """Each worker on its own schedule: a death is seen within 0.2 s, whatever another
        worker's restart delay."""
        while not self._stopping:
            self._read_events(timeout=0.2)
            now = time.monotonic()
            for index, worker in list(self._workers.items()):
                if self._stopping:
                    break
                if not worker.gone and not worker.process.is_alive():
                    self._read_events(timeout=0.05)  # its last words, if it sent any
                    if self._stopping:
                        break
                    worker.gone = True
                    code = worker.process.exitcode
                    if worker.first and not worker.listening:
                        log.error("nhuman: worker %d exited (code %s) before it listened", index, code)
                        self.stop()
                        return 1
                    self._forget(index, worker)
                    self._deaths[index] = 0 if worker.listening else self._deaths[index] + 1
                    first, longest = RESTART_DELAY_S
                    delay = min(longest, first * 2 ** self._deaths[index])
                    log.warning("nhuman: worker %d exited (code %s); another in %.0f s", index, code, delay)
                    self._restart_at[index] = now + delay
                elif index in self._restart_at and now >= self._restart_at[index]:
                    del self._restart_at[index]
                    self._spawn(index, first=False)
        return 0

    def _read_events(self, timeout: float) -> None:
        """What the workers have said: "listening" (the serving line once all have), "died"
        (why, logged)."""
        readers = {w.events: i for i, w in self._workers.items() if not w.events.closed}
        for reader in multiprocessing.connection.wait(list(readers), timeout):
            index = readers[reader]
            try:
                kind, value = reader.recv()
            except (EOFError, OSError):  # the worker has exited: nothing more will come
                reader.close()
                continue
            if kind == "listening":
                self._workers[index].listening = True
            elif kind == "died":
                log.error("nhuman: worker %d: %s", index, value)
        self._announce()

    def _announce(self) -> None:
        if self._announced or not all(w.listening for w in self._workers.values()):
            return
        self._announced = True
        s = self.settings
        print(serving_line(s.host, self.http_port, self.grpc_port, s.model, self.count), file=sys.stderr, flush=True)

    def _forget(self, index: int, worker: _Worker) -> None:
        """A dead worker's live gauges leave the metrics (its counters stay in the sums), and
        the model calls it was running leave the shared count."""
        from prometheus_client import multiprocess

        self._calls[index] = 0
        with contextlib.suppress(Exception):
            multiprocess.mark_process_dead(worker.process.pid, self._metrics_dir)

    def _wait_all(self) -> None:
        """Each worker drains within its grace period; one that outlives it by 10 s is killed."""
        self.stop()  # for a worker spawned while the signal came
        deadline = time.monotonic() + self.settings.shutdown_grace_s + 10.0
        for worker in self._workers.values():
            worker.process.join(max(0.0, deadline - time.monotonic()))
            if worker.process.is_alive():
                log.error("nhuman: worker %s did not stop in time; killing it", worker.process.name)
                worker.process.kill()
                worker.process.join(5)
            worker.events.close()


def supervise(settings: Settings, count: int) -> int:
    """Raises `service.auth.ConfigError` (bad keys or certificate) before any worker starts."""
    from service.auth import api_keys, tls_files

    tls_files(settings)
    api_keys(settings)
    return Supervisor(settings, count).run()
