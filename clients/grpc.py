"""gRPC clients of the nhuman service (``nhuman.v1.Predictor``): `GrpcClient` and `AsyncGrpcClient`.

    with GrpcClient("127.0.0.1:50051") as client:
        prediction = client.predict(snapshot)
        for reply in client.stream(snapshots()):      # one reply per snapshot, in order
            plan = choose(reply.result())

``stream`` keeps one bidirectional ``StreamPredict`` call open: snapshots go in as an
iterator (an async iterator for `AsyncGrpcClient`), replies come out as they are
answered, each a `StreamReply` tagged with its request id. A bad snapshot gives a reply
whose ``error`` is set, and the stream goes on. ``newest_first=True`` asks the server to
predict only the newest of the snapshots waiting: each older one comes back at once with a
`clients.errors.Superseded` error (``reply.superseded``), still in order. ``deadline_ms``
(on ``predict`` and ``stream``, or per snapshot, `Snapshot.deadline_ms`) lets the server
answer DEADLINE_EXCEEDED instead of predicting a snapshot that is too old. Unary calls retry
RESOURCE_EXHAUSTED (when overloaded) and UNAVAILABLE with backoff (a `Retry`); a stream is
not retried (its replies would repeat). Errors carry the server's status, kind, field and
reason, read from the rich status details of a unary call (``google.rpc.Status``).

Options are keyword-only: ``timeout`` (seconds per unary call; streams have none unless
given), ``retry``, ``options`` (channel arguments), ``api_key`` (sent as the metadata
``authorization: Bearer <key>`` on every call), ``tls`` and ``root_certificates`` (a TLS
channel; the PEM of the CA to trust, a path or bytes, implies ``tls``; without it the
system's CAs) and ``channel``, the seam to pass a channel of your own (interceptors, a test
double); the client then does not close it.
The protobuf code is the client's own copy (`clients._proto`), not the service's.
"""

from __future__ import annotations

import asyncio
import itertools
import time
from collections.abc import AsyncIterable, AsyncIterator, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import grpc
import grpc.aio
import numpy as np
from google.rpc import error_details_pb2
from grpc_status import rpc_status

from clients._proto.nhuman.v1 import predictor_pb2 as pb
from clients._proto.nhuman.v1 import predictor_pb2_grpc as pb_grpc
from clients.errors import InvalidRequest, NhumanError, ServerError, Superseded, Timeout, Unavailable
from clients.retry import Retry
from clients.types import (
    AgentPrediction,
    Limits,
    ModelInfo,
    ModelRef,
    Prediction,
    Snapshot,
    StreamReply,
    Timing,
    as_snapshot,
)

DEFAULT_TARGET = "127.0.0.1:50051"
DEFAULT_TIMEOUT = 10.0
# The service may send up to 64 MiB (grpc_max_send_bytes); gRPC's own default is 4 MiB.
DEFAULT_OPTIONS: tuple[tuple[str, Any], ...] = (("grpc.max_receive_message_length", 64 * 1024 * 1024),)
_RETRY_CODES = frozenset({"RESOURCE_EXHAUSTED", "UNAVAILABLE"})
_STATUS_CODES = {code.value[0]: code for code in grpc.StatusCode}
_OUTPUT = {"samples": pb.OUTPUT_SAMPLES, "most_likely": pb.OUTPUT_MOST_LIKELY}

StreamItem = Snapshot | Mapping[str, Any] | tuple[str, Snapshot | Mapping[str, Any]]
T = TypeVar("T")


# Conversion --------------------------------------------------------------------------


def _points(array: np.ndarray) -> list[pb.Point]:
    return [pb.Point(x=x, y=y) for x, y in array.tolist()]


def to_request(snapshot: Snapshot | Mapping[str, Any], *, deadline_ms: int | None = None) -> pb.PredictRequest:
    """The ``PredictRequest`` of a snapshot (the same fields as the HTTP JSON); ``deadline_ms``
    applies where the snapshot sets none."""
    s = as_snapshot(snapshot)
    if s.deadline_ms is None and deadline_ms is not None:
        s = s.replace(deadline_ms=deadline_ms)
    request = pb.PredictRequest(
        dt=s.dt,
        agents=[pb.Agent(id=a.id, type=a.type, history=_points(a.history)) for a in s.agents],
        output=_OUTPUT[s.output],
    )
    for name in ("horizon", "num_samples", "seed", "deadline_ms"):
        value = getattr(s, name)
        if value is not None:
            setattr(request, name, int(value))
    if s.conditioning_agent is not None:
        request.conditioning.agent_id = s.conditioning_agent
        for plan in s.plans:
            request.conditioning.plans.add(points=_points(plan))
    return request


def from_response(response: pb.PredictResponse, *, request_id: str | None = None) -> Prediction:
    """A `Prediction` from a ``PredictResponse``: samples (S, H, 2) float64 (float32 on the wire)."""
    m, t = response.model, response.timing
    return Prediction(
        model=ModelRef(m.name, m.version, m.dt, m.horizon, tuple(m.node_types)),
        edges=tuple((e.a, e.b) for e in response.edges),
        predictions=tuple(
            AgentPrediction(
                agent_id=p.agent_id,
                plan_index=p.plan_index if p.HasField("plan_index") else None,
                samples=np.asarray(p.samples, dtype=np.float64).reshape(p.num_samples, p.horizon, 2),
                latent=np.asarray(p.latent, dtype=np.int64),
            )
            for p in response.predictions
        ),
        seed=response.seed,
        timing=Timing(t.queue_ms, t.model_ms, t.batch_size, t.total_ms),
        request_id=request_id,
    )


def from_model_info(info: pb.ModelInfo) -> ModelInfo:
    lim = info.limits
    return ModelInfo(
        name=info.name,
        version=info.version,
        dt=info.dt,
        horizon=info.horizon,
        history_length=info.history_length,
        node_types=tuple(info.node_types),
        edge_radius=info.edge_radius,
        parameters=info.parameters,
        precision=info.precision,
        decoder=info.decoder,
        most_likely=info.most_likely,
        latent_sampling=info.latent_sampling,
        frame=info.frame,
        limits=Limits(
            lim.max_agents,
            lim.max_plans,
            lim.max_samples,
            lim.max_horizon,
            lim.max_history_points,
            lim.max_output_points,
        ),
    )


def error_for(
    code: str, message: str, *, kind: str | None = None, field: str | None = None, reason: str | None = None
) -> NhumanError:
    """The client error for a gRPC status code name and message (and, from a server that sends
    them, the error's kind, field and reason)."""
    grpc_code = grpc.StatusCode.__members__.get(code, grpc.StatusCode.UNKNOWN)
    extra = {"status": code, "grpc_code": grpc_code, "field": field, "reason": reason}
    if code == "INVALID_ARGUMENT":
        return InvalidRequest(message, code=kind or "invalid_argument", **extra)
    if _too_large(code, kind, message):  # HTTP's 413: the request itself, which no retry cures
        return InvalidRequest(message, code="payload_too_large", **{**extra, "reason": reason or message})
    if code in _RETRY_CODES:
        return Unavailable(message, code=kind or code.lower(), **extra)
    if code == "DEADLINE_EXCEEDED":
        return Timeout(message, code=kind or "deadline_exceeded", **extra)
    return ServerError(message, code=kind or code.lower(), **extra)


def from_error(error: pb.Error) -> NhumanError:
    """The client error of an ``nhuman.v1.Error`` (a stream's error reply, or a unary call's details)."""
    status = _STATUS_CODES.get(error.status)  # absent (0): an older server, which sends ``code`` alone
    code = status.name if error.status and status is not None else error.code or "UNKNOWN"
    field = error.field if error.HasField("field") else None
    return error_for(code, error.message, kind=error.kind or None, field=field, reason=error.reason or None)


def _too_large(code: str, kind: str | None, message: str) -> bool:
    """Whether a RESOURCE_EXHAUSTED refused the request's size: the server says so by its kind,
    gRPC's own check of what the server receives by its message alone ("SERVER: Received
    message larger than max"; an answer over a send or receive limit is not the request's)."""
    if code != "RESOURCE_EXHAUSTED":
        return False
    if kind is not None:
        return kind == "payload_too_large"
    return "Received message larger than max" in message and "CLIENT" not in message


def _detail(exc: grpc.RpcError, message_type: type[T]) -> T | None:
    """The first detail of ``message_type`` in a failed call's ``google.rpc.Status``, if any."""
    try:
        status = rpc_status.from_call(exc)  # a sync call's error and grpc.aio's both answer synchronously
    except (ValueError, AttributeError, TypeError):
        return None
    for detail in status.details if status is not None else ():
        if detail.Is(message_type.DESCRIPTOR):  # type: ignore[attr-defined]
            out = message_type()
            detail.Unpack(out)
            return out
    return None


def _rich_error(exc: grpc.RpcError) -> pb.Error | None:
    """The ``nhuman.v1.Error`` in a failed call's status details, if the server sent one."""
    return _detail(exc, pb.Error)


def _retry_after(exc: grpc.RpcError) -> float | None:
    """Seconds the server asks the client to wait (``google.rpc.RetryInfo``, HTTP's Retry-After)."""
    info = _detail(exc, error_details_pb2.RetryInfo)
    if info is None or not info.HasField("retry_delay"):
        return None
    return info.retry_delay.seconds + info.retry_delay.nanos / 1e9


def _rpc_error(exc: grpc.RpcError) -> NhumanError:
    rich = _rich_error(exc)
    if rich is not None:
        return from_error(rich)
    code = exc.code() if hasattr(exc, "code") else None
    details = exc.details() if hasattr(exc, "details") else None
    name = code.name if code is not None else "UNKNOWN"
    return error_for(name, details or name)


def _retryable(error: NhumanError) -> bool:
    # Unavailable is RESOURCE_EXHAUSTED or UNAVAILABLE; an answer over a size limit would be as
    # large the next time.
    return isinstance(error, Unavailable) and "larger than max" not in error.message


def _stream_messages(
    items: Iterable[StreamItem], options: pb.StreamOptions | None, deadline_ms: int | None
) -> Iterator[pb.StreamPredictRequest]:
    for n, item in enumerate(items):
        yield _stream_message(n, item, options, deadline_ms)


def _stream_message(
    n: int, item: StreamItem, options: pb.StreamOptions | None, deadline_ms: int | None
) -> pb.StreamPredictRequest:
    request_id, snapshot = item if isinstance(item, tuple) else (str(n), item)
    message = pb.StreamPredictRequest(request_id=request_id, request=to_request(snapshot, deadline_ms=deadline_ms))
    if options is not None:
        message.options.CopyFrom(options)
    return message


def stream_options(newest_first: bool, max_in_flight: int | None) -> pb.StreamOptions | None:
    """The ``StreamOptions`` every message carries (None: the server's defaults, in order): the
    first fixes them, and should it be refused, the next ones are refused alike, not run in order."""
    if not newest_first and max_in_flight is None:
        return None
    options = pb.StreamOptions(mode=pb.STREAM_MODE_NEWEST_FIRST if newest_first else pb.STREAM_MODE_IN_ORDER)
    if max_in_flight is not None:
        options.max_in_flight = max_in_flight
    return options


def _reply(message: pb.StreamPredictResponse) -> StreamReply:
    result = message.WhichOneof("result")
    if result == "error":
        return StreamReply(message.request_id, error=from_error(message.error))
    if result == "superseded":
        return StreamReply(message.request_id, error=Superseded(message.request_id, message.superseded.by_request_id))
    return StreamReply(message.request_id, prediction=from_response(message.prediction, request_id=message.request_id))


def _options(options: Sequence[tuple[str, Any]] | None) -> list[tuple[str, Any]]:
    merged = dict(DEFAULT_OPTIONS)
    merged.update(dict(options or ()))
    return list(merged.items())


Certificates = bytes | str | Path


def _credentials(tls: bool, root_certificates: Certificates | None) -> grpc.ChannelCredentials | None:
    """TLS credentials, or None for a plain-text channel."""
    if root_certificates is None:
        return grpc.ssl_channel_credentials() if tls else None
    pem = root_certificates if isinstance(root_certificates, bytes) else Path(root_certificates).read_bytes()
    return grpc.ssl_channel_credentials(root_certificates=pem)


def _metadata(api_key: str | None) -> tuple[tuple[str, str], ...] | None:
    return None if api_key is None else (("authorization", f"Bearer {api_key}"),)


# Clients -----------------------------------------------------------------------------


class GrpcClient:
    """Blocking gRPC client; ``with GrpcClient(target) as c:`` closes its channel on exit."""

    def __init__(
        self,
        target: str = DEFAULT_TARGET,
        *,
        timeout: float | None = DEFAULT_TIMEOUT,
        retry: Retry | None = None,
        options: Sequence[tuple[str, Any]] | None = None,
        api_key: str | None = None,
        tls: bool = False,
        root_certificates: Certificates | None = None,
        channel: grpc.Channel | None = None,
    ) -> None:
        self.target = target
        self.timeout = timeout
        self.retry = Retry() if retry is None else retry
        self._metadata = _metadata(api_key)
        self._owns_channel = channel is None
        if channel is None:
            credentials = _credentials(tls, root_certificates)
            if credentials is None:
                channel = grpc.insecure_channel(target, options=_options(options))
            else:
                channel = grpc.secure_channel(target, credentials, options=_options(options))
        self._channel = channel
        self._stub = pb_grpc.PredictorStub(self._channel)

    def __enter__(self) -> GrpcClient:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        if self._owns_channel:
            self._channel.close()

    def _unary(self, method: Any, request: Any, timeout: float | None) -> Any:
        for attempt in range(1, self.retry.attempts + 1):
            try:
                return method(request, timeout=self.timeout if timeout is None else timeout, metadata=self._metadata)
            except grpc.RpcError as exc:
                error = _rpc_error(exc)
                if not _retryable(error) or attempt == self.retry.attempts:
                    raise error from None
                wait = self.retry.delay(attempt, _retry_after(exc))
            time.sleep(wait)
        raise AssertionError("unreachable")  # pragma: no cover

    def predict(
        self, snapshot: Snapshot | Mapping[str, Any], *, timeout: float | None = None, deadline_ms: int | None = None
    ) -> Prediction:
        """Unary ``Predict``: the futures of every agent of ``snapshot``; ``deadline_ms``: the
        server's deadline for it where the snapshot sets none (DEADLINE_EXCEEDED raises `Timeout`)."""
        request = to_request(snapshot, deadline_ms=deadline_ms)
        return from_response(self._unary(self._stub.Predict, request, timeout))

    def model(self, *, timeout: float | None = None) -> ModelInfo:
        """``GetModel``: the served model and the request limits."""
        return from_model_info(self._unary(self._stub.GetModel, pb.GetModelRequest(), timeout))

    def stream(
        self,
        snapshots: Iterable[StreamItem],
        *,
        timeout: float | None = None,
        newest_first: bool = False,
        max_in_flight: int | None = None,
        deadline_ms: int | None = None,
    ) -> Iterator[StreamReply]:
        """One ``StreamPredict`` call: a reply per snapshot, in order, as each is answered.

        Items are snapshots (request ids "0", "1", ... by position) or ``(request_id,
        snapshot)`` pairs. The iterator is read on gRPC's own thread, so it may block
        (waiting for the next perception tick). A failure of the whole stream raises.
        ``newest_first``: of the snapshots waiting, the server predicts the newest and
        answers the older ones superseded (``reply.superseded``); ``max_in_flight``: the
        stream's snapshots in the model at once (server default: 1 newest first, 8 in
        order); ``deadline_ms``: each snapshot's deadline where it sets none.
        """
        messages = _stream_messages(snapshots, stream_options(newest_first, max_in_flight), deadline_ms)
        call = self._stub.StreamPredict(messages, timeout=timeout, metadata=self._metadata)
        try:
            for message in call:
                yield _reply(message)
        except grpc.RpcError as exc:
            raise _rpc_error(exc) from None
        finally:
            call.cancel()


async def _aiter(items: Iterable[T] | AsyncIterable[T]) -> AsyncIterator[T]:
    if isinstance(items, AsyncIterable):
        async for item in items:
            yield item
    else:
        for item in items:
            yield item


class AsyncGrpcClient:
    """grpc.aio client, the calls of `GrpcClient` awaited; ``async with AsyncGrpcClient(target) as c:``."""

    def __init__(
        self,
        target: str = DEFAULT_TARGET,
        *,
        timeout: float | None = DEFAULT_TIMEOUT,
        retry: Retry | None = None,
        options: Sequence[tuple[str, Any]] | None = None,
        api_key: str | None = None,
        tls: bool = False,
        root_certificates: Certificates | None = None,
        channel: grpc.aio.Channel | None = None,
    ) -> None:
        self.target = target
        self.timeout = timeout
        self.retry = Retry() if retry is None else retry
        self._metadata = _metadata(api_key)
        self._owns_channel = channel is None
        if channel is None:
            credentials = _credentials(tls, root_certificates)
            if credentials is None:
                channel = grpc.aio.insecure_channel(target, options=_options(options))
            else:
                channel = grpc.aio.secure_channel(target, credentials, options=_options(options))
        self._channel = channel
        self._stub = pb_grpc.PredictorStub(self._channel)

    async def __aenter__(self) -> AsyncGrpcClient:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    async def close(self) -> None:
        if self._owns_channel:
            await self._channel.close()

    async def _unary(self, method: Any, request: Any, timeout: float | None) -> Any:
        for attempt in range(1, self.retry.attempts + 1):
            try:
                return await method(
                    request, timeout=self.timeout if timeout is None else timeout, metadata=self._metadata
                )
            except grpc.RpcError as exc:
                error = _rpc_error(exc)
                if not _retryable(error) or attempt == self.retry.attempts:
                    raise error from None
                wait = self.retry.delay(attempt, _retry_after(exc))
            await asyncio.sleep(wait)
        raise AssertionError("unreachable")  # pragma: no cover

    async def predict(
        self, snapshot: Snapshot | Mapping[str, Any], *, timeout: float | None = None, deadline_ms: int | None = None
    ) -> Prediction:
        """Unary ``Predict``: the futures of every agent of ``snapshot`` (``deadline_ms`` as `GrpcClient.predict`)."""
        request = to_request(snapshot, deadline_ms=deadline_ms)
        return from_response(await self._unary(self._stub.Predict, request, timeout))

    async def model(self, *, timeout: float | None = None) -> ModelInfo:
        """``GetModel``: the served model and the request limits."""
        return from_model_info(await self._unary(self._stub.GetModel, pb.GetModelRequest(), timeout))

    async def stream(
        self,
        snapshots: AsyncIterable[StreamItem] | Iterable[StreamItem],
        *,
        timeout: float | None = None,
        newest_first: bool = False,
        max_in_flight: int | None = None,
        deadline_ms: int | None = None,
    ) -> AsyncIterator[StreamReply]:
        """One ``StreamPredict`` call: a reply per snapshot (an async or plain iterable), in order;
        the options of `GrpcClient.stream`."""
        counter = itertools.count()
        options = stream_options(newest_first, max_in_flight)

        async def messages() -> AsyncIterator[pb.StreamPredictRequest]:
            async for item in _aiter(snapshots):
                n = next(counter)
                yield _stream_message(n, item, options, deadline_ms)

        call = self._stub.StreamPredict(messages(), timeout=timeout, metadata=self._metadata)
        try:
            async for message in call:
                yield _reply(message)
        except grpc.RpcError as exc:
            raise _rpc_error(exc) from None
        finally:
            call.cancel()
