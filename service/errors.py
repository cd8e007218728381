"""The service's one exception tree and its one error model, the same over both transports.

::

    ServiceError                      kind               HTTP  gRPC status
    ├── InvalidInput(field, reason)   invalid_argument    422  INVALID_ARGUMENT
    ├── Unauthenticated               unauthenticated     401  UNAUTHENTICATED
    ├── PayloadTooLarge               payload_too_large   413  RESOURCE_EXHAUSTED
    ├── Overloaded                    overloaded          503  RESOURCE_EXHAUSTED
    ├── Unavailable                                       503  UNAVAILABLE
    │   ├── NotReady                  not_ready
    │   └── ShuttingDown              shutting_down
    ├── DeadlineExceeded              deadline_exceeded   504  DEADLINE_EXCEEDED
    ├── ModelFailure                  model_failure       500  INTERNAL
    └── RouteError                    http_error          404  NOT_FOUND, 405 UNIMPLEMENTED (HTTP only)
    (ServiceError itself)             internal            500  INTERNAL

Every error carries the same fields on both transports: ``status`` (the canonical gRPC
status code, `Code`), ``kind`` (the stable name above), ``field`` (the path of the request
field at fault, or None), ``reason`` (why, without the field) and ``message`` (``"field:
reason"``, or the reason). HTTP sends them as the JSON error body (its HTTP status from
`service.http_app.HTTP_STATUS`); gRPC as ``nhuman.v1.Error``, in a stream's answer and in
the rich status details of a unary call (`service.grpc_app`). ``python -m service.errors``
prints the table of docs/errors.md.
"""

from __future__ import annotations

from enum import IntEnum


class Code(IntEnum):
    """The canonical gRPC status codes (google.rpc.Code; ``nhuman.v1.Code`` has the same numbers)."""

    OK = 0
    CANCELLED = 1
    UNKNOWN = 2
    INVALID_ARGUMENT = 3
    DEADLINE_EXCEEDED = 4
    NOT_FOUND = 5
    ALREADY_EXISTS = 6
    PERMISSION_DENIED = 7
    RESOURCE_EXHAUSTED = 8
    FAILED_PRECONDITION = 9
    ABORTED = 10
    OUT_OF_RANGE = 11
    UNIMPLEMENTED = 12
    INTERNAL = 13
    UNAVAILABLE = 14
    DATA_LOSS = 15
    UNAUTHENTICATED = 16


class ServiceError(Exception):
    """Anything the service answers with an error instead of a prediction."""

    kind = "internal"  # stable machine-readable name (HTTP's JSON ``code``, gRPC's ``Error.kind``)
    status = Code.INTERNAL  # canonical gRPC status code
    when = "an unexpected failure in the server (logged there)"
    action = "report it; retrying may help"

    def __init__(self, reason: str, *, field: str | None = None) -> None:
        message = reason if field is None else f"{field}: {reason}"
        super().__init__(message)
        self.message = message
        self.field = field
        self.reason = reason


class InvalidInput(ServiceError):
    """The request cannot be used: ``field`` names the culprit, ``reason`` says why."""

    kind = "invalid_argument"
    status = Code.INVALID_ARGUMENT
    when = "the request breaks a rule: `field` names the part at fault, `reason` says which rule"
    action = "fix the request; the same request always fails"

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(reason, field=field)


class Unauthenticated(ServiceError):
    kind = "unauthenticated"
    status = Code.UNAUTHENTICATED
    when = "the server wants an API key and the request has none, or a wrong one"
    action = "send `Authorization: Bearer <key>` (metadata `authorization` over gRPC)"


class PayloadTooLarge(ServiceError):
    kind = "payload_too_large"
    status = Code.RESOURCE_EXHAUSTED
    when = "the HTTP body is over `max_body_bytes` (gRPC refuses such a message itself: this code, no details)"
    action = "send less (fewer agents, shorter histories); do not retry as is"


class Overloaded(ServiceError):
    kind = "overloaded"
    status = Code.RESOURCE_EXHAUSTED
    when = "the model's queue is full (`queue_max`), or too many streams are open"
    action = "retry after a short wait (HTTP: `Retry-After`)"


class Unavailable(ServiceError):
    kind = "unavailable"
    status = Code.UNAVAILABLE


class NotReady(Unavailable):
    kind = "not_ready"
    when = "the model is still loading, or failed to load (the reason says which)"
    action = "retry once `/readyz` (or gRPC health) says ready"


class ShuttingDown(Unavailable):
    kind = "shutting_down"
    when = "the server is draining (SIGTERM); a stream ends with this status"
    action = "retry on another replica (reconnect)"


class DeadlineExceeded(ServiceError):
    kind = "deadline_exceeded"
    status = Code.DEADLINE_EXCEEDED
    when = "no answer within the earliest of `deadline_ms`, the call's deadline and `request_timeout_s`"
    action = "send a newer snapshot; one that expired while waiting never reached the model"


class ModelFailure(ServiceError):
    kind = "model_failure"
    status = Code.INTERNAL
    when = "the model call that held this request raised (the other requests of its batch fail too)"
    action = "retry; report it if it persists"


class RouteError(ServiceError):
    """HTTP only: the router's own answer (no such route: 404, method not allowed: 405)."""

    kind = "http_error"

    def __init__(self, reason: str, status: Code) -> None:
        super().__init__(reason)
        self.status = status


# Every error the service answers with, in the order of the docs' table.
ERRORS: tuple[type[ServiceError], ...] = (
    InvalidInput,
    Unauthenticated,
    PayloadTooLarge,
    Overloaded,
    NotReady,
    ShuttingDown,
    DeadlineExceeded,
    ModelFailure,
    ServiceError,
)


def markdown_table() -> str:
    """The table of docs/errors.md: every error's kind, HTTP status, gRPC status, meaning and remedy."""
    from service.http_app import http_status_of

    lines = [
        "| `kind` | HTTP | gRPC `status` | when | what to do |",
        "|---|---|---|---|---|",
    ]
    for cls in ERRORS:
        lines.append(f"| `{cls.kind}` | {http_status_of(cls)} | `{cls.status.name}` | {cls.when} | {cls.action} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    from service import errors  # the classes http_app maps, not this __main__ module's copies

    print(errors.markdown_table(), end="")
