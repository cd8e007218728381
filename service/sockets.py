"""Where the servers listen: ``host:port`` as gRPC and URLs write it, the TCP sockets bound
for them (one process's, or the workers' and their supervisor's), and the line `nhuman serve`
prints once it serves. Light: the supervisor of several workers imports it without torch."""

from __future__ import annotations

import socket


def address(host: str, port: int) -> str:
    """``host:port``, an IPv6 host in brackets (``[::]:50051``), as gRPC and URLs write it."""
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def tcp_socket(host: str, port: int, *, reuse_port: bool = False, what: str = "") -> socket.socket:
    """A TCP socket bound to ``(host, port)`` (0: a free port), not yet listening, with
    SO_REUSEADDR (a port whose old connections are in TIME_WAIT is free) and, with
    ``reuse_port``, SO_REUSEPORT (one of several sockets on the port). A port it cannot have
    raises OSError naming ``what`` listens there and the address."""
    # proto=IPPROTO_TCP matters: asyncio sets TCP_NODELAY on accepted sockets only when the
    # socket says it is TCP; without it every response waits for Nagle and the delayed ACK.
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    if reuse_port:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        where = f" for {what}" if what else ""
        raise OSError(f"cannot listen{where} on {address(host, port)}: {exc.strerror}") from None
    return sock


def serving_line(host: str, http_port: int, grpc_port: int, model: object, workers: int = 1) -> str:
    """What `nhuman serve` prints once it serves (tests and benchmarks read the ports from it)."""
    several = f", {workers} workers" if workers > 1 else ""
    return (
        f"nhuman: serving HTTP on http://{address(host, http_port)} and gRPC on {address(host, grpc_port)} "
        f"(model {model}{several})"
    )
