"""Retry with exponential backoff, shared by the HTTP and gRPC clients.

A call is retried only when the server said "not now" (HTTP 503, gRPC RESOURCE_EXHAUSTED
or UNAVAILABLE) or no connection could be made; the service is stateless, so
repeating a prediction is safe. The server's ``Retry-After`` header (HTTP) or
``google.rpc.RetryInfo`` (gRPC) lengthens the wait, never beyond ``max_backoff``.
"""

from __future__ import annotations

import random
from dataclasses import dataclass


@dataclass(frozen=True)
class Retry:
    """How often and how long to retry: ``Retry(attempts=1)`` never retries."""

    # Tries in all, the first included.
    attempts: int = 4
    # Seconds before the first retry; doubles (times ``multiplier``) on each next one.
    backoff: float = 0.05
    multiplier: float = 2.0
    # Longest wait between two tries, in seconds (Retry-After included).
    max_backoff: float = 1.0
    # Fraction of each wait drawn at random (0: exact waits), so clients do not retry in step.
    jitter: float = 0.1

    def __post_init__(self) -> None:
        if self.attempts < 1:
            raise ValueError(f"attempts: {self.attempts} is less than 1")
        if min(self.backoff, self.max_backoff, self.jitter) < 0 or self.multiplier < 1 or self.jitter > 1:
            raise ValueError("backoff, max_backoff and jitter must be >= 0, jitter <= 1, multiplier >= 1")

    def delay(self, retry: int, retry_after: float | None = None) -> float:
        """Seconds to wait before retry number ``retry`` (1 for the first retry)."""
        wait = self.backoff * self.multiplier ** (retry - 1)
        if retry_after is not None:
            wait = max(wait, retry_after)
        wait = min(wait, self.max_backoff)
        if self.jitter:
            wait *= 1.0 - self.jitter * random.random()
        return wait


NO_RETRY = Retry(attempts=1)
