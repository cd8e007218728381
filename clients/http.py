"""HTTP clients of the nhuman service: `Client` (blocking) and `AsyncClient` (asyncio), over httpx.

    with Client("http://127.0.0.1:8000", timeout=2.0) as client:
        prediction = client.predict(snapshot)
        prediction.samples(plan_index=0)          # (agents, samples, horizon, 2)

Both take the same keyword-only options: ``timeout`` (seconds or an ``httpx.Timeout``),
``retry`` (a `Retry`: 503s and refused connections are retried with backoff),
``headers``, ``api_key`` (sent as ``Authorization: Bearer <key>``), ``root_certificates``
(the PEM file of the CA to trust for an ``https://`` URL; without it the system's CAs),
and ``transport``, the seam that lets tests answer without a network
(``httpx.MockTransport``). ``predict(..., deadline_ms=...)`` sends the body's
``deadline_ms`` (where the snapshot sets none): the server answers 504 (`Timeout`) rather
than predict a snapshot it cannot answer in time. Errors are those of `clients.errors`,
with the status, kind, field and reason of the server's JSON error body.
"""

from __future__ import annotations

import asyncio
import ssl
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import grpc
import httpx

from clients.errors import InvalidRequest, NhumanError, ServerError, Timeout, Unavailable
from clients.retry import Retry
from clients.types import ModelInfo, Prediction, Snapshot, as_snapshot

DEFAULT_URL = "http://127.0.0.1:8000"
DEFAULT_TIMEOUT = 10.0
_RETRY_STATUS = frozenset({503})
# The canonical code of an error body without ``status`` (an older server), by HTTP status.
_GRPC_CODE = {
    401: grpc.StatusCode.UNAUTHENTICATED,
    404: grpc.StatusCode.NOT_FOUND,
    413: grpc.StatusCode.RESOURCE_EXHAUSTED,
    422: grpc.StatusCode.INVALID_ARGUMENT,
    500: grpc.StatusCode.INTERNAL,
    503: grpc.StatusCode.UNAVAILABLE,
    504: grpc.StatusCode.DEADLINE_EXCEEDED,
}


class _RetryLater(Exception):
    """Internal: this try failed in a way worth retrying; ``error`` is what to raise at the end."""

    def __init__(self, error: NhumanError, retry_after: float | None = None) -> None:
        self.error = error
        self.retry_after = retry_after


def _body(response: httpx.Response) -> dict[str, Any]:
    try:
        body = response.json()
    except ValueError:
        return {}
    return body if isinstance(body, dict) else {}


def _retry_after(response: httpx.Response) -> float | None:
    value = response.headers.get("retry-after")
    try:
        return max(0.0, float(value)) if value is not None else None
    except ValueError:
        return None


def _check(response: httpx.Response) -> dict[str, Any]:
    """The JSON of a 2xx answer; otherwise raises the matching error (or `_RetryLater`)."""
    if response.is_success:
        try:
            return response.json()
        except ValueError:
            raise ServerError("answer is not JSON", code="bad_answer", status=response.status_code) from None
    body = _body(response)
    status = response.status_code
    message = str(body.get("message") or response.reason_phrase or f"HTTP {status}")
    code = str(body.get("kind") or body.get("code") or "http_error")
    fallback = _GRPC_CODE.get(status, grpc.StatusCode.UNKNOWN)
    grpc_code = grpc.StatusCode.__members__.get(str(body.get("status")), fallback)
    field, reason = body.get("field"), body.get("reason")
    extra: dict[str, Any] = {"code": code, "status": status, "grpc_code": grpc_code, "field": field, "reason": reason}
    if status in _RETRY_STATUS:
        raise _RetryLater(Unavailable(message, **extra), _retry_after(response))
    if status in (413, 422):
        raise InvalidRequest(message, **extra)
    if status == 504:
        raise Timeout(message, **extra)
    raise ServerError(message, **extra)


def _transport_error(exc: httpx.TransportError) -> NhumanError:
    if isinstance(exc, httpx.TimeoutException):
        return Timeout(f"no answer in time: {exc}", code="timeout")
    return Unavailable(f"{type(exc).__name__}: {exc}", code="connection")


def _timeout(value: float | httpx.Timeout | None) -> httpx.Timeout:
    return value if isinstance(value, httpx.Timeout) else httpx.Timeout(value)


def _headers(headers: Mapping[str, str] | None, api_key: str | None) -> dict[str, str]:
    out = dict(headers or {})
    if api_key is not None:
        out["Authorization"] = f"Bearer {api_key}"
    return out


def _verify(root_certificates: str | Path | None) -> ssl.SSLContext | bool:
    return True if root_certificates is None else ssl.create_default_context(cafile=str(root_certificates))


class _Base:
    def __init__(self, retry: Retry | None) -> None:
        self.retry = Retry() if retry is None else retry

    @staticmethod
    def _predict_body(snapshot: Snapshot | Mapping[str, Any], deadline_ms: int | None) -> dict[str, Any]:
        body = as_snapshot(snapshot).to_json()
        if deadline_ms is not None:
            body.setdefault("deadline_ms", int(deadline_ms))
        return body


class Client(_Base):
    """Blocking HTTP client; a context manager (``with Client(url) as c:``) that owns its connections."""

    def __init__(
        self,
        base_url: str = DEFAULT_URL,
        *,
        timeout: float | httpx.Timeout | None = DEFAULT_TIMEOUT,
        retry: Retry | None = None,
        headers: Mapping[str, str] | None = None,
        api_key: str | None = None,
        root_certificates: str | Path | None = None,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        super().__init__(retry)
        self._http = httpx.Client(
            base_url=base_url,
            timeout=_timeout(timeout),
            headers=_headers(headers, api_key),
            verify=_verify(root_certificates),
            transport=transport,
        )

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    @property
    def base_url(self) -> str:
        return str(self._http.base_url).rstrip("/")

    def _call(self, method: str, path: str, *, json: Any = None, timeout: Any = None) -> dict[str, Any]:
        extra = {} if timeout is None else {"timeout": _timeout(timeout)}
        for attempt in range(1, self.retry.attempts + 1):
            try:
                try:
                    return _check(self._http.request(method, path, json=json, **extra))
                except httpx.ConnectError as exc:
                    raise _RetryLater(_transport_error(exc)) from None
                except httpx.TransportError as exc:
                    raise _transport_error(exc) from None
            except _RetryLater as later:
                if attempt == self.retry.attempts:
                    raise later.error from None
                time.sleep(self.retry.delay(attempt, later.retry_after))
        raise AssertionError("unreachable")  # pragma: no cover

    def predict(
        self, snapshot: Snapshot | Mapping[str, Any], *, timeout: float | None = None, deadline_ms: int | None = None
    ) -> Prediction:
        """``POST /predict``: the futures of every agent of ``snapshot`` (a `Snapshot` or its JSON);
        ``deadline_ms``: the server's deadline for it where the snapshot sets none (504: `Timeout`)."""
        body = self._predict_body(snapshot, deadline_ms)
        return Prediction.from_json(self._call("POST", "/predict", json=body, timeout=timeout))

    def model(self) -> ModelInfo:
        """``GET /model``: the served model and the request limits."""
        return ModelInfo.from_json(self._call("GET", "/model"))

    def healthy(self) -> bool:
        """``GET /healthz`` answers 200 (the process is alive)."""
        try:
            return self._http.get("/healthz").status_code == 200
        except httpx.TransportError:
            return False

    def ready(self) -> bool:
        """``GET /readyz`` answers 200 (the model is loaded and the server is not draining)."""
        try:
            return self._http.get("/readyz").status_code == 200
        except httpx.TransportError:
            return False

    def wait_ready(self, timeout: float = 60.0, *, interval: float = 0.2) -> None:
        """Block until `ready`, or raise `Unavailable` after ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        while not self.ready():
            if time.monotonic() > deadline:
                raise Unavailable(f"{self.base_url} not ready after {timeout:g} s", code="not_ready")
            time.sleep(interval)


class AsyncClient(_Base):
    """asyncio HTTP client, the same calls as `Client` awaited; ``async with AsyncClient(url) as c:``."""

    def __init__(
        self,
        base_url: str = DEFAULT_URL,
        *,
        timeout: float | httpx.Timeout | None = DEFAULT_TIMEOUT,
        retry: Retry | None = None,
        headers: Mapping[str, str] | None = None,
        api_key: str | None = None,
        root_certificates: str | Path | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
    ) -> None:
        super().__init__(retry)
        self._http = httpx.AsyncClient(
            base_url=base_url,
            timeout=_timeout(timeout),
            headers=_headers(headers, api_key),
            verify=_verify(root_certificates),
            transport=transport,
        )

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    @property
    def base_url(self) -> str:
        return str(self._http.base_url).rstrip("/")

    async def _call(self, method: str, path: str, *, json: Any = None, timeout: Any = None) -> dict[str, Any]:
        extra = {} if timeout is None else {"timeout": _timeout(timeout)}
        for attempt in range(1, self.retry.attempts + 1):
            try:
                try:
                    return _check(await self._http.request(method, path, json=json, **extra))
                except httpx.ConnectError as exc:
                    raise _RetryLater(_transport_error(exc)) from None
                except httpx.TransportError as exc:
                    raise _transport_error(exc) from None
            except _RetryLater as later:
                if attempt == self.retry.attempts:
                    raise later.error from None
                await asyncio.sleep(self.retry.delay(attempt, later.retry_after))
        raise AssertionError("unreachable")  # pragma: no cover

    async def predict(
        self, snapshot: Snapshot | Mapping[str, Any], *, timeout: float | None = None, deadline_ms: int | None = None
    ) -> Prediction:
        """``POST /predict``: the futures of every agent of ``snapshot`` (``deadline_ms`` as `Client.predict`)."""
        body = self._predict_body(snapshot, deadline_ms)
        return Prediction.from_json(await self._call("POST", "/predict", json=body, timeout=timeout))

    async def model(self) -> ModelInfo:
        """``GET /model``: the served model and the request limits."""
        return ModelInfo.from_json(await self._call("GET", "/model"))

    async def healthy(self) -> bool:
        try:
            return (await self._http.get("/healthz")).status_code == 200
        except httpx.TransportError:
            return False

    async def ready(self) -> bool:
        try:
            return (await self._http.get("/readyz")).status_code == 200
        except httpx.TransportError:
            return False
