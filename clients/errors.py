"""What a call can raise: one small tree, the same for HTTP and gRPC.

    NhumanError                 anything the service or the connection refused
    ├── InvalidRequest          422 / INVALID_ARGUMENT: ``field`` and ``reason`` say what is wrong
    ├── Unavailable             503 / RESOURCE_EXHAUSTED / UNAVAILABLE / no connection, after the retries
    ├── Timeout                 no answer in time: the client's timeout, 504 or DEADLINE_EXCEEDED
    └── ServerError             anything else (5xx, INTERNAL, an answer that is not the contract's)

``status`` is the HTTP status (an int) or the gRPC status code name (a str), None when
there was no answer at all; ``code`` and ``message`` are the server's own.
"""

from __future__ import annotations


class NhumanError(Exception):
    """Base class of every error a client raises."""

    def __init__(self, message: str, *, code: str = "error", status: int | str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.code = code
        self.status = status


class InvalidRequest(NhumanError):
    """The server rejected the snapshot; ``field`` names the part at fault, ``reason`` says why."""

    def __init__(
        self,
        message: str,
        *,
        code: str = "invalid_argument",
        status: int | str | None = None,
        field: str | None = None,
        reason: str | None = None,
    ) -> None:
        super().__init__(message, code=code, status=status)
        if field is None and reason is None and ": " in message:
            field, reason = message.split(": ", 1)
        self.field = field
        self.reason = reason


class Unavailable(NhumanError):
    """Overloaded, not ready, draining or unreachable, still so after the retries: try later."""


class Timeout(NhumanError):
    """No answer within the time allowed."""


class ServerError(NhumanError):
    """Any other failure of the server."""
