"""What a call can raise: one small tree, the same for HTTP and gRPC.

    NhumanError                 anything the service or the connection refused
    ├── InvalidRequest          422 / INVALID_ARGUMENT: ``field`` and ``reason`` say what is wrong;
    │                           413 / RESOURCE_EXHAUSTED ``payload_too_large``: the request is over the size limit
    ├── Unavailable             503 / RESOURCE_EXHAUSTED / UNAVAILABLE / no connection, after the retries
    ├── Timeout                 no answer in time: the client's timeout, 504 or DEADLINE_EXCEEDED
    ├── Superseded              (a stream's reply, newest first) a newer snapshot took this one's place
    └── ServerError             anything else (5xx, INTERNAL, an answer that is not the contract's)

The server's error model is the same on both transports (docs/errors.md), and so are these
attributes: ``grpc_code`` (the canonical status, a ``grpc.StatusCode``), ``code`` (the
server's ``kind``: "invalid_argument", "overloaded", "not_ready"...), ``field`` (the path of
the request field at fault, or None) and ``reason`` (why, without the field). ``status`` is
the transport's own: the HTTP status (an int) or the gRPC status code name (a str); None
when there was no answer at all.
"""

from __future__ import annotations

import grpc


class NhumanError(Exception):
    """Base class of every error a client raises."""

    def __init__(
        self,
        message: str,
        *,
        code: str = "error",
        status: int | str | None = None,
        grpc_code: grpc.StatusCode | None = None,
        field: str | None = None,
        reason: str | None = None,
    ) -> None:
        super().__init__(message)
        self.message = message
        self.code = code
        self.status = status
        self.grpc_code = grpc_code
        self.field = field
        self.reason = message if reason is None and field is None else reason


class InvalidRequest(NhumanError):
    """The server rejected the snapshot; ``field`` names the part at fault, ``reason`` says why."""

    def __init__(
        self,
        message: str,
        *,
        code: str = "invalid_argument",
        status: int | str | None = None,
        grpc_code: grpc.StatusCode | None = grpc.StatusCode.INVALID_ARGUMENT,
        field: str | None = None,
        reason: str | None = None,
    ) -> None:
        if field is None and reason is None and ": " in message:  # a server without the field and reason
            field, reason = message.split(": ", 1)
        super().__init__(message, code=code, status=status, grpc_code=grpc_code, field=field, reason=reason)


class Unavailable(NhumanError):
    """Overloaded, not ready, draining or unreachable, still so after the retries: try later."""


class Timeout(NhumanError):
    """No answer within the time allowed."""


class Superseded(NhumanError):
    """A newest-first stream's snapshot that was not predicted: ``by_request_id`` took its place."""

    def __init__(self, request_id: str, by_request_id: str) -> None:
        super().__init__(f"{request_id}: superseded by the newer snapshot {by_request_id}", code="superseded")
        self.request_id = request_id
        self.by_request_id = by_request_id


class ServerError(NhumanError):
    """Any other failure of the server."""
