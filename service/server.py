"""Both transports in one process, over one predictor and one batcher, and their shutdown
(`service.workers` runs several such processes on the same ports).

``Server.start`` binds HTTP (uvicorn) and gRPC, starts the predictor (the model loads in
the background: ``/readyz`` and gRPC health say when it is ready). ``Server.shutdown``
is what SIGTERM triggers:

1. gRPC health turns NOT_SERVING, ``/readyz`` 503, and new predictions are refused
   (503 / UNAVAILABLE);
2. queued and running predictions get up to ``shutdown_grace_s`` to finish;
3. both servers go on refusing until no request has come for ``QUIET_S`` (at most
   ``LINGER_MAX_S``): a client whose last answer has just gone out gets a clean 503 /
   UNAVAILABLE for its next request instead of meeting a server that is closing;
4. the gRPC server stops (``server.stop(grace)``) and uvicorn closes its connections;
5. the batcher and the model thread end.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import time
from collections.abc import Iterator

import grpc
import uvicorn

from service.auth import api_keys, tls_files
from service.grpc_app import create_grpc_server, set_serving
from service.http_app import create_app
from service.predictor import Predictor
from service.settings import Settings
from service.sockets import address, tcp_socket

log = logging.getLogger(__name__)

QUIET_S = 0.1  # on shutdown, refusals go on until no request has come for this long
LINGER_MAX_S = 1.0  # ... but no longer than this (nor past the grace period)


class _Uvicorn(uvicorn.Server):
    """uvicorn without its own signal handling: `Server` owns SIGTERM."""

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        yield


def _bind(host: str, port: int, reuse_port: bool = False) -> socket.socket:
    """The HTTP socket, listening; ``reuse_port``: one of several workers' on the port (`service.workers`)."""
    sock = tcp_socket(host, port, reuse_port=reuse_port, what="HTTP")
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.listen(2048)
    sock.setblocking(False)
    return sock


class Server:
    def __init__(self, settings: Settings, predictor: Predictor | None = None, *, reuse_port: bool = False) -> None:
        """Raises `service.auth.ConfigError` if the key or certificate settings cannot be used.
        ``reuse_port``: listen beside the other workers on the same ports (`service.workers`)."""
        self.settings = settings
        self._reuse_port = reuse_port
        self._tls = tls_files(settings)  # read once, checked to be a certificate and its key
        api_keys(settings)  # fail here, before anything listens
        self.predictor = predictor or Predictor(settings)
        self.http_port: int | None = None
        self.grpc_port: int | None = None
        self._stopping = asyncio.Event()
        self._done = asyncio.Event()
        self._http: _Uvicorn | None = None
        self._http_task: asyncio.Task | None = None
        self._watch_task: asyncio.Task | None = None

    async def start(self) -> None:
        s = self.settings
        await self.predictor.start()
        self._grpc, self._health = create_grpc_server(s, self.predictor, reuse_port=self._reuse_port)
        await set_serving(self._health, False)
        where = address(s.host, s.grpc_port)
        if self._tls is None:
            self.grpc_port = self._grpc.add_insecure_port(where)
        else:
            cert, key = self._tls
            self.grpc_port = self._grpc.add_secure_port(where, grpc.ssl_server_credentials([(key, cert)]))
        if self.grpc_port == 0:
            raise OSError(f"cannot listen for gRPC on {where}")
        await self._grpc.start()
        sock = _bind(s.host, s.http_port, self._reuse_port)
        self.http_port = sock.getsockname()[1]
        config = uvicorn.Config(
            create_app(s, self.predictor),
            lifespan="on",
            log_level="warning",
            access_log=False,
            timeout_graceful_shutdown=max(1, int(s.shutdown_grace_s)),
            limit_concurrency=None,
            timeout_keep_alive=30,
            ssl_certfile=s.tls_cert_file if self._tls is not None else None,
            ssl_keyfile=s.tls_key_file if self._tls is not None else None,
        )
        self._http = _Uvicorn(config)
        self._http_task = asyncio.create_task(self._http.serve(sockets=[sock]), name="nhuman-http")
        while not self._http.started:
            if self._http_task.done():
                self._http_task.result()
                raise RuntimeError("HTTP server stopped during start-up")
            await asyncio.sleep(0.01)
        self._watch_task = asyncio.create_task(self._watch_readiness(), name="nhuman-health")

    async def _watch_readiness(self) -> None:
        """gRPC health follows the predictor: SERVING once loaded (and until draining)."""
        await asyncio.gather(self.predictor.wait_loaded(), return_exceptions=True)
        if self.predictor.ready and not self._stopping.is_set():
            await set_serving(self._health, True)

    async def shutdown(self) -> None:
        """Graceful: stop taking work, let in-flight work finish (grace period), stop."""
        if self._stopping.is_set():
            await self._done.wait()
            return
        self._stopping.set()
        grace = self.settings.shutdown_grace_s
        deadline = time.monotonic() + grace
        log.info("nhuman: shutting down (grace %.1f s)", grace)
        await set_serving(self._health, False)
        self.predictor.begin_drain()
        drained = await self.predictor.drain(grace)
        if not drained:
            log.warning("nhuman: grace period over with requests still in flight")
        linger_end = min(deadline, time.monotonic() + LINGER_MAX_S)
        while (now := time.monotonic()) < linger_end and now - self.predictor.last_request < QUIET_S:
            await asyncio.sleep(QUIET_S / 4)
        await self._grpc.stop(max(0.0, deadline - time.monotonic()))
        if self._http is not None and self._http_task is not None:
            self._http.should_exit = True
            await self._http_task
        if self._watch_task is not None:
            self._watch_task.cancel()
        await self.predictor.stop()
        self._done.set()

    async def wait(self) -> None:
        await self._done.wait()

    @property
    def stopping(self) -> bool:
        return self._stopping.is_set()

    def request_shutdown(self) -> None:
        """Signal-handler safe: schedule `shutdown` on the running loop."""
        if not self._stopping.is_set():
            asyncio.get_running_loop().create_task(self.shutdown())
