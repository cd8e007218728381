"""The ``nhuman`` command.

``nhuman serve``: HTTP and gRPC, in one process or in several workers on the same ports
(`service.workers`; flags win over ``NHUMAN_*`` variables).
``nhuman predict SCENE.json``: the client command of `clients.cli`, imported only when
asked for, so that serving never loads the client and the client never loads torch.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import logging
import signal
import sys
from collections.abc import Sequence

from pydantic import ValidationError

from service.auth import ConfigError
from service.settings import Settings
from service.sockets import serving_line
from service.workers import supervise, worker_count

log = logging.getLogger(__name__)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="nhuman", description="nhuman trajectory prediction service")
    commands = parser.add_subparsers(dest="command", required=True)
    serve = commands.add_parser("serve", help="serve HTTP and gRPC (every setting also reads NHUMAN_<NAME>)")
    serve.add_argument("--host", help="listen address (NHUMAN_HOST, default 127.0.0.1)")
    serve.add_argument("--http-port", type=int, help="HTTP port (NHUMAN_HTTP_PORT, default 8000)")
    serve.add_argument("--grpc-port", type=int, help="gRPC port (NHUMAN_GRPC_PORT, default 50051)")
    serve.add_argument("--model", help="model artifact (NHUMAN_MODEL, default the shipped pedestrians.pt)")
    commands.add_parser("predict", help="send a scene to a running server (see nhuman predict --help)", add_help=False)
    return parser


def freeze_heap() -> int:
    """What the process holds once the model is loaded and warmed up (torch, the web
    frameworks, the model: ~200,000 objects the cyclic garbage collector tracks) goes into
    the collector's permanent generation, so that a full collection walks only what
    requests have left rather than the whole heap, with every other thread held up
    meanwhile (benchmarks/results/reliability.md). Called before the server reports ready,
    so no request waits for this one collection. -> how many objects were frozen."""
    gc.collect()
    gc.freeze()
    frozen = gc.get_freeze_count()
    log.info("nhuman: %d objects moved out of the garbage collector's way", frozen)
    return frozen


async def serve(settings: Settings) -> None:
    # Here, not at the top: a supervisor of several workers never imports torch.
    from service.predictor import Predictor
    from service.server import Server

    server = Server(settings, Predictor(settings, before_ready=freeze_heap))
    await server.start()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, server.request_shutdown)
    print(serving_line(settings.host, server.http_port, server.grpc_port, settings.model), file=sys.stderr, flush=True)
    await server.wait()


def settings_from_args(argv: Sequence[str] | None = None, **internal: object) -> Settings:
    """Settings from ``NHUMAN_*`` variables, overridden by the flags that were given (and by
    ``internal`` constants, for `service.testing`'s server)."""
    args = _parser().parse_args(argv)
    overrides = {k: v for k, v in vars(args).items() if k != "command" and v is not None}
    try:
        return Settings(**overrides, **internal)
    except (ValidationError, ValueError) as exc:
        raise SystemExit(f"nhuman: bad settings:\n{exc}") from None


def main(argv: Sequence[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["predict"]:
        from clients.cli import main as client_main  # the one place service reaches the clients

        sys.exit(client_main(argv))
    run(settings_from_args(argv))


def run(settings: Settings) -> None:
    """Serve until SIGTERM or SIGINT, then exit 0 (1: a worker could not listen)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        workers = worker_count(settings)
    except ValueError as exc:
        raise SystemExit(f"nhuman: {exc}") from None
    try:
        if workers > 1:
            sys.exit(supervise(settings, workers))
        asyncio.run(serve(settings))
    except (ConfigError, OSError) as exc:  # OSError: a port in use (or not ours to bind)
        raise SystemExit(f"nhuman: {exc}") from None
    sys.exit(0)
