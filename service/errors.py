"""The service's one exception tree; each transport maps it in one place.

::

    ServiceError                    HTTP   gRPC
    ├── InvalidInput(field, reason)  422   INVALID_ARGUMENT
    ├── Unauthenticated              401   UNAUTHENTICATED      (no valid API key)
    ├── PayloadTooLarge              413   RESOURCE_EXHAUSTED
    ├── Overloaded                   503   RESOURCE_EXHAUSTED   (queue full: retry later)
    ├── Unavailable                  503   UNAVAILABLE
    │   ├── NotReady                                            (model loading, or failed to load)
    │   └── ShuttingDown                                        (SIGTERM received: draining)
    ├── DeadlineExceeded             504   DEADLINE_EXCEEDED
    └── ModelFailure                 500   INTERNAL             (the model call raised)

The mapping tables are `service.http_app.HTTP_STATUS` and `service.grpc_app.GRPC_CODE`.
The message of every error is ``"field: reason"`` where a field is at fault, and is the
same on both transports.
"""

from __future__ import annotations


class ServiceError(Exception):
    """Anything the service answers with an error instead of a prediction."""

    code = "internal"  # stable machine-readable name, in the HTTP error body

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class InvalidInput(ServiceError):
    """The request cannot be used: ``field`` names the culprit, ``reason`` says why."""

    code = "invalid_argument"

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


class Unauthenticated(ServiceError):
    code = "unauthenticated"


class PayloadTooLarge(ServiceError):
    code = "payload_too_large"


class Overloaded(ServiceError):
    code = "overloaded"


class Unavailable(ServiceError):
    code = "unavailable"


class NotReady(Unavailable):
    code = "not_ready"


class ShuttingDown(Unavailable):
    code = "shutting_down"


class DeadlineExceeded(ServiceError):
    code = "deadline_exceeded"


class ModelFailure(ServiceError):
    code = "model_failure"
