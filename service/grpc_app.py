"""gRPC adapter (grpc.aio): the typed servicer, one converter, one error mapping.

``nhuman.v1.Predictor``: ``Predict``, ``StreamPredict``, ``GetModel``, plus the standard
health service (``grpc.health.v1``: SERVING once the model is ready, NOT_SERVING while
loading or draining) and server reflection. Message size limits and the concurrent-RPC
limit come from the settings; a call's deadline and a request's ``deadline_ms`` (the
earlier) cap its wait in the batcher.

A failed unary call ends with the error's canonical status, its message, and rich details
(``grpc-status-details-bin``, a ``google.rpc.Status``): the ``nhuman.v1.Error`` that a
stream would answer, plus the standard ``ErrorInfo``, ``BadRequest`` (a field at fault)
and ``RetryInfo`` (worth retrying), for clients in any language.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass
from typing import Any

import grpc
import numpy as np
from google.protobuf import duration_pb2
from google.protobuf.message import DecodeError
from google.rpc import error_details_pb2, status_pb2
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from grpc_status import rpc_status

from model.graph import Agent
from service.auth import ApiKeys, api_keys
from service.errors import (
    DeadlineExceeded,
    InvalidInput,
    Overloaded,
    ServiceError,
    ShuttingDown,
    Unauthenticated,
    Unavailable,
)
from service.gen.nhuman.v1 import predictor_pb2 as pb
from service.gen.nhuman.v1 import predictor_pb2_grpc as pb_grpc
from service.predictor import LARGE_ANSWER, Prediction, Predictor, Query
from service.settings import Settings

log = logging.getLogger(__name__)

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Predictor"].full_name  # "nhuman.v1.Predictor"

ERROR_DOMAIN = "nhuman"  # google.rpc.ErrorInfo.domain of every error
_STATUS_CODES = {code.value[0]: code for code in grpc.StatusCode}


def grpc_code(error: ServiceError) -> grpc.StatusCode:
    """The error's canonical status (`service.errors.Code`) as grpc's enum: the same number."""
    return _STATUS_CODES[int(error.status)]


def error_message(error: ServiceError) -> pb.Error:
    """``nhuman.v1.Error``: the fields of the HTTP error body, with the same values."""
    out = pb.Error(
        code=error.status.name, message=error.message, status=int(error.status), kind=error.kind, reason=error.reason
    )
    if error.field is not None:
        out.field = error.field
    return out


def rich_status(error: ServiceError) -> grpc.Status:
    """The status a unary call ends with: code, message and ``google.rpc.Status`` details."""
    metadata = {} if error.field is None else {"field": error.field}
    details: list[Any] = [
        error_message(error),
        error_details_pb2.ErrorInfo(reason=error.kind.upper(), domain=ERROR_DOMAIN, metadata=metadata),
    ]
    if error.field is not None:
        violation = error_details_pb2.BadRequest.FieldViolation(field=error.field, description=error.reason)
        details.append(error_details_pb2.BadRequest(field_violations=[violation]))
    if isinstance(error, (Overloaded, Unavailable)):  # HTTP's 503 with Retry-After: 1
        details.append(error_details_pb2.RetryInfo(retry_delay=duration_pb2.Duration(seconds=1)))
    status = status_pb2.Status(code=int(error.status), message=error.message)
    for detail in details:
        status.details.add().Pack(detail)
    return rpc_status.to_status(status)


async def abort(context: grpc.aio.ServicerContext, error: ServiceError) -> None:
    """End the call with ``error``'s `rich_status` (raises, as ``context.abort`` does)."""
    status = rich_status(error)
    await context.abort(status.code, status.details, status.trailing_metadata)


def _service_error(exc: Exception) -> ServiceError:
    """Anything a handler raised, as a ServiceError (unexpected ones become INTERNAL, logged)."""
    if isinstance(exc, ServiceError):
        return exc
    log.exception("unexpected error in a gRPC handler")
    return ServiceError(f"internal error: {type(exc).__name__}")


# Conversion --------------------------------------------------------------------------


class Undecodable:
    """Bytes that are not a valid message of the RPC's request type, handed to the servicer in
    place of the message so that it answers INVALID_ARGUMENT like any bad input (gRPC's own
    failed deserialization answers UNKNOWN and ends a whole stream). It stands in for a
    ``StreamPredictRequest`` too: its ``request_id`` is the one its bytes hold where they can
    be read that far (else empty, and the reason says so), and it is its own ``request``."""

    def __init__(self, type_name: str, error: Exception, request_id: str | None = None) -> None:
        reason = f"cannot decode the {type_name} message: {str(error).rpartition(': ')[2] or type(error).__name__}"
        if request_id is None and type_name == STREAM_REQUEST:
            reason += "; its request_id could not be read either"
        self.request_id = request_id or ""
        self.error = InvalidInput("request", reason)

    @property
    def request(self) -> Undecodable:
        return self


STREAM_REQUEST = pb.StreamPredictRequest.DESCRIPTOR.full_name
_REQUEST_ID = pb.StreamPredictRequest.DESCRIPTOR.fields_by_name["request_id"].number


def _read_varint(data: bytes, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = data[pos]  # IndexError past the end
        value |= (byte & 0x7F) << shift
        pos += 1
        if byte < 0x80:
            return value, pos
        shift += 7
        if shift >= 70:
            raise ValueError("varint too long")


def read_request_id(data: bytes) -> str | None:
    """The ``request_id`` field of a ``StreamPredictRequest`` whose bytes do not decode as a whole:
    the top-level fields are walked until the bytes break; None if no readable id came first."""
    found: str | None = None
    pos = 0
    try:
        while pos < len(data):
            key, pos = _read_varint(data, pos)
            number, wire_type = key >> 3, key & 7
            if wire_type == 0:
                _, pos = _read_varint(data, pos)
            elif wire_type in (1, 5):
                pos += 8 if wire_type == 1 else 4
            elif wire_type == 2:
                length, pos = _read_varint(data, pos)
                if pos + length > len(data):
                    break
                if number == _REQUEST_ID:
                    found = data[pos : pos + length].decode("utf-8")
                pos += length
            else:
                break
    except (IndexError, ValueError):  # UnicodeDecodeError is a ValueError
        pass
    return found


def lenient(message_type: Any) -> Callable[[bytes], Any]:
    """A request deserializer that returns an `Undecodable` where ``FromString`` would raise."""
    name = message_type.DESCRIPTOR.full_name

    def decode(data: bytes) -> Any:
        try:
            return message_type.FromString(data)
        except DecodeError as exc:
            return Undecodable(name, exc, read_request_id(data) if name == STREAM_REQUEST else None)

    return decode


def _point_arrays(sequences: Sequence[Any]) -> list[np.ndarray]:
    """Each sequence of points as an (n, 2) float64 array: views of one array made in one
    call (one numpy conversion per request, not per agent)."""
    flat = np.array([c for points in sequences for p in points for c in (p.x, p.y)], dtype=np.float64)
    bounds = list(itertools.accumulate((len(points) for points in sequences), initial=0))
    flat = flat.reshape(-1, 2)
    return [flat[lo:hi] for lo, hi in itertools.pairwise(bounds)]


def to_query(request: pb.PredictRequest | Undecodable) -> Query:
    if isinstance(request, Undecodable):
        raise request.error
    has_cond = request.HasField("conditioning")
    cond = request.conditioning
    histories = [a.history for a in request.agents]
    plans = [p.points for p in cond.plans] if has_cond else []
    arrays = _point_arrays(histories + plans)
    agents = [Agent(a.id, a.type, h) for a, h in zip(request.agents, arrays[: len(histories)], strict=True)]
    if request.output not in (pb.OUTPUT_UNSPECIFIED, pb.OUTPUT_SAMPLES, pb.OUTPUT_MOST_LIKELY):
        raise InvalidInput("output", f"unknown output {request.output}; use OUTPUT_SAMPLES or OUTPUT_MOST_LIKELY")
    return Query(
        agents=agents,
        dt=request.dt if request.HasField("dt") else None,
        conditioning_agent=cond.agent_id if has_cond else None,
        plans=arrays[len(histories) :] if has_cond else (),
        horizon=request.horizon if request.HasField("horizon") else None,
        num_samples=request.num_samples if request.HasField("num_samples") else None,
        most_likely=request.output == pb.OUTPUT_MOST_LIKELY,
        seed=request.seed if request.HasField("seed") else None,
    )


def _varint(value: int) -> bytes:
    out = bytearray()
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


_SAMPLES_KEY = _varint(pb.AgentPrediction.DESCRIPTOR.fields_by_name["samples"].number << 3 | 2)  # length-delimited


def packed_samples(samples: np.ndarray) -> bytes:
    """``AgentPrediction.samples`` in protobuf's wire format (a packed repeated float: the
    key, the byte length, little-endian float32s), from the array's bytes. Merged into a
    message this is what ``samples=array.ravel().tolist()`` sets, without a Python float per
    value, on the event loop."""
    data = np.ascontiguousarray(samples, dtype="<f4").tobytes()
    return _SAMPLES_KEY + _varint(len(data)) + data


def from_prediction(prediction: Prediction, model: dict[str, Any]) -> pb.PredictResponse:
    t = prediction.timing
    out = pb.PredictResponse(
        model=pb.ModelRef(**model),
        edges=[pb.Edge(a=a, b=b) for a, b in prediction.scene.edges],
        seed=prediction.seed,
        timing=pb.Timing(queue_ms=t.queue_ms, model_ms=t.model_ms, batch_size=t.batch_size, total_ms=t.total_ms),
    )
    for p in prediction.scene.predictions:
        samples = p.samples
        entry = out.predictions.add(  # in place: append would copy the message
            agent_id=p.agent_id,
            num_samples=samples.shape[0],
            horizon=samples.shape[1],
            latent=p.latent.tolist(),
        )
        entry.MergeFromString(packed_samples(samples))
        if p.plan_index is not None:
            entry.plan_index = p.plan_index
    return out


def model_info(info: dict[str, Any]) -> pb.ModelInfo:
    return pb.ModelInfo(**{**info, "limits": pb.Limits(**info["limits"])})


# The servicer ------------------------------------------------------------------------


@dataclass(frozen=True)
class StreamOptions:
    """A stream's mode, fixed by its first decodable message (``nhuman.v1.StreamOptions``)."""

    newest_first: bool
    max_in_flight: int  # snapshots of the stream in the model at once

    def describe(self) -> str:
        mode = "STREAM_MODE_NEWEST_FIRST" if self.newest_first else "STREAM_MODE_IN_ORDER"
        return f"{mode} with max_in_flight {self.max_in_flight}"


def stream_options(message: pb.StreamPredictRequest, limit: int) -> StreamOptions:
    """The options a message asks for (the defaults where it sets none); raises InvalidInput."""
    options = message.options
    mode = options.mode
    if mode not in (pb.STREAM_MODE_UNSPECIFIED, pb.STREAM_MODE_IN_ORDER, pb.STREAM_MODE_NEWEST_FIRST):
        raise InvalidInput("options.mode", f"unknown mode {mode}; use STREAM_MODE_IN_ORDER or STREAM_MODE_NEWEST_FIRST")
    newest = mode == pb.STREAM_MODE_NEWEST_FIRST
    depth = options.max_in_flight if options.HasField("max_in_flight") else (1 if newest else limit)
    if not 1 <= depth <= limit:
        raise InvalidInput("options.max_in_flight", f"must be between 1 and {limit}, got {depth}")
    return StreamOptions(newest, depth)


class NewestFirst:
    """The turns of one newest-first stream: one model call of its snapshots at a time. A
    snapshot that finds the stream idle goes at once; the others wait, and of those only the
    newest ``depth`` are kept (each older one superseded at once). When the call ends, all
    that wait go into the next call together: under overload a call predicts the ``depth``
    newest snapshots, which costs less per snapshot than one call each."""

    def __init__(self, depth: int) -> None:
        self.depth = depth
        self.running = 0  # snapshots of the stream in the model call now
        self._waiting: deque[tuple[str, asyncio.Future[str | None]]] = deque()

    async def turn(self, request_id: str) -> str | None:
        """Wait for a turn: None once the snapshot may go to the model (call `done` after), or
        the id of the newer snapshot that superseded it while it waited."""
        if len(self._waiting) >= self.depth:
            _, oldest = self._waiting.popleft()
            if not oldest.done():
                oldest.set_result(request_id)
        if self.running == 0 and not self._waiting:
            self.running = 1
            return None
        turn: asyncio.Future[str | None] = asyncio.get_running_loop().create_future()
        self._waiting.append((request_id, turn))
        try:
            return await turn
        except BaseException:  # its deadline passed, or the stream ended
            with contextlib.suppress(ValueError):  # not there once superseded or given its turn
                self._waiting.remove((request_id, turn))
            if turn.done() and not turn.cancelled() and turn.result() is None:
                self.done()  # given a turn at the moment it gave up: its call goes on without it
            raise

    def done(self) -> None:
        """A snapshot left the model; once the call's last one has, all that wait take their turn."""
        self.running -= 1
        if self.running == 0:
            while self._waiting:
                _, turn = self._waiting.popleft()
                if not turn.done():
                    self.running += 1
                    turn.set_result(None)


class Window:
    """Replies a stream holds unsent (computing, or waiting for older ones): its reader waits
    while ``held >= limit``, so an unread stream cannot grow without bound (backpressure)."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.held = 0
        self._freed = asyncio.Event()

    async def take(self) -> None:
        while self.held >= self.limit:
            self._freed.clear()
            await self._freed.wait()
        self.held += 1

    def release(self) -> None:
        self.held -= 1
        self._freed.set()


class StreamState:
    """One stream's options, fixed by its first decodable message, and what they make: the
    `Window` of its replies and, newest first, its `NewestFirst` turns."""

    def __init__(self, settings: Settings) -> None:
        self.limit = settings.stream_max_in_flight
        self.max_replies = settings.stream_max_replies
        self.options: StreamOptions | None = None
        self.turns: NewestFirst | None = None
        self.window = Window(self.limit)

    def admit(self, message: pb.StreamPredictRequest | Undecodable) -> InvalidInput | None:
        """Fix the options at the first decodable message; the error for a message that sets
        options the stream cannot take (it is answered with it, and the stream goes on)."""
        if isinstance(message, Undecodable):
            return None  # answered INVALID_ARGUMENT by its task; it fixes nothing
        try:
            asked = stream_options(message, self.limit)
        except InvalidInput as exc:
            return exc
        if self.options is None:
            self.options = asked
            self.turns = NewestFirst(asked.max_in_flight) if asked.newest_first else None
            self.window.limit = self.max_replies if asked.newest_first else asked.max_in_flight
        elif message.HasField("options") and asked != self.options:
            reason = f"set by the stream's first message only: this stream is {self.options.describe()}"
            return InvalidInput("options", reason)
        return None


class PredictorServicer(pb_grpc.PredictorServicer):
    def __init__(self, settings: Settings, predictor: Predictor) -> None:
        self.settings = settings
        self.predictor = predictor
        self.metrics = predictor.metrics
        self._streams = 0  # StreamPredict calls open now

    @staticmethod
    def _timeout(request: Any, context: grpc.aio.ServicerContext, received: float) -> float | None:
        """Seconds from ``received`` the request may take: the call's deadline and the request's
        ``deadline_ms``, the earlier (None: neither is set; the server's request timeout applies)."""
        limits = []
        remaining = context.time_remaining()
        if remaining is not None:
            limits.append(remaining + (time.monotonic() - received))
        if not isinstance(request, Undecodable) and request.HasField("deadline_ms"):
            limits.append(request.deadline_ms / 1000.0)
        timeout = min(limits, default=None)
        if timeout is not None and timeout <= time.monotonic() - received:
            raise DeadlineExceeded("deadline exceeded before the request was queued")
        return timeout

    async def _predict(
        self, request: pb.PredictRequest, context: grpc.aio.ServicerContext, received: float
    ) -> pb.PredictResponse:
        """Raises ServiceError; the callers map it."""
        timeout = self._timeout(request, context, received)
        prediction = await self.predictor.predict(to_query(request), timeout=timeout, received=received)
        return await self._response(prediction)

    async def _response(self, prediction: Prediction) -> pb.PredictResponse:
        if prediction.values > LARGE_ANSWER:
            return await asyncio.to_thread(from_prediction, prediction, self.predictor.model_ref())
        return from_prediction(prediction, self.predictor.model_ref())

    async def Predict(self, request: pb.PredictRequest, context: grpc.aio.ServicerContext) -> pb.PredictResponse:
        started = time.monotonic()
        try:
            response = await self._predict(request, context, started)
        except asyncio.CancelledError:  # the client cancelled or went away: its queued work is dropped
            self.metrics.observe_request("grpc", "CANCELLED", time.monotonic() - started)
            raise
        except Exception as exc:
            error = _service_error(exc)
            self.metrics.observe_request("grpc", grpc_code(error).name, time.monotonic() - started)
            await abort(context, error)
        self.metrics.observe_request("grpc", "OK", time.monotonic() - started)
        return response

    async def _newest(
        self, message: pb.StreamPredictRequest, context: grpc.aio.ServicerContext, received: float, turns: NewestFirst
    ) -> pb.StreamPredictResponse:
        """A newest-first snapshot: checked at once (a bad or expired one supersedes nothing),
        then it waits for a turn, and is predicted unless a newer one supersedes it first."""
        request = message.request
        timeout = self._timeout(request, context, received)
        query = to_query(request)
        job = self.predictor.prepare(query)
        try:
            async with asyncio.timeout(None if timeout is None else received + timeout - time.monotonic()):
                newer = await turns.turn(message.request_id)
        except TimeoutError:
            raise DeadlineExceeded(f"no answer within {timeout:.3f} s") from None
        if newer is not None:
            superseded = pb.Superseded(by_request_id=newer)
            return pb.StreamPredictResponse(request_id=message.request_id, superseded=superseded)
        try:
            # Eager: the stream's waiting snapshots were all queued together; none come to wait for.
            prediction = await self.predictor.predict(query, timeout=timeout, received=received, job=job, eager=True)
        finally:
            turns.done()  # the next snapshot's turn: its model call overlaps this one's encoding
        response = await self._response(prediction)
        return pb.StreamPredictResponse(request_id=message.request_id, prediction=response)

    async def _answer(
        self,
        message: pb.StreamPredictRequest,
        context: grpc.aio.ServicerContext,
        received: float,
        turns: NewestFirst | None,
    ) -> pb.StreamPredictResponse:
        """One snapshot's reply: its prediction, superseded, or its error (ShuttingDown raises)."""
        try:
            if turns is not None:
                reply = await self._newest(message, context, received, turns)
            else:
                response = await self._predict(message.request, context, received)
                reply = pb.StreamPredictResponse(request_id=message.request_id, prediction=response)
        except asyncio.CancelledError:  # the stream ended early: its queued snapshots are dropped
            self.metrics.observe_request("grpc_stream", "CANCELLED", time.monotonic() - received)
            raise
        except Exception as exc:
            error = _service_error(exc)
            self.metrics.observe_request("grpc_stream", grpc_code(error).name, time.monotonic() - received)
            if isinstance(error, ShuttingDown):
                raise error from None  # ends the stream: the client reconnects elsewhere
            return pb.StreamPredictResponse(request_id=message.request_id, error=error_message(error))
        outcome = "SUPERSEDED" if reply.WhichOneof("result") == "superseded" else "OK"
        self.metrics.observe_request("grpc_stream", outcome, time.monotonic() - received)
        return reply

    def _refused(self, message: pb.StreamPredictRequest, error: ServiceError) -> asyncio.Future:
        """The reply to a message refused before it got a task (its options are wrong)."""
        self.metrics.observe_request("grpc_stream", grpc_code(error).name, 0.0)
        reply = asyncio.get_running_loop().create_future()
        reply.set_result(pb.StreamPredictResponse(request_id=message.request_id, error=error_message(error)))
        return reply

    async def StreamPredict(
        self, request_iterator: AsyncIterator[pb.StreamPredictRequest], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[pb.StreamPredictResponse]:
        """Requests are read ahead so one stream's snapshots can share a batch; answers go out
        strictly in request order. In order (the default), up to ``max_in_flight`` snapshots are
        predicted at once and the reader waits beyond that. Newest first, `NewestFirst` gives
        the turns, and the reader goes on until ``stream_max_replies`` replies wait to be sent.
        A bad snapshot gets an error answer and the stream goes on; once the server drains
        (SIGTERM), the next snapshot ends the stream with UNAVAILABLE, after the answers
        already being computed."""
        limit = self.settings.grpc_max_streams
        if self._streams >= limit:
            self.metrics.observe_request("grpc_stream", "RESOURCE_EXHAUSTED", 0.0)
            await abort(context, Overloaded(f"too many open streams: at most {limit} at once; retry later"))
        self._streams += 1
        try:
            async for response in self._stream(request_iterator, context):
                yield response
        finally:
            self._streams -= 1

    async def _stream(
        self, request_iterator: AsyncIterator[pb.StreamPredictRequest], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[pb.StreamPredictResponse]:
        stream = StreamState(self.settings)
        window = stream.window
        answers: asyncio.Queue[asyncio.Future | None] = asyncio.Queue()

        async def read() -> None:
            try:
                async for message in request_iterator:
                    received = time.monotonic()
                    refusal = stream.admit(message)
                    await window.take()
                    if refusal is not None:
                        reply = self._refused(message, refusal)
                    else:
                        reply = asyncio.ensure_future(self._answer(message, context, received, stream.turns))
                    answers.put_nowait(reply)
            finally:
                answers.put_nowait(None)

        reader = asyncio.ensure_future(read())
        task: asyncio.Future | None = None
        try:
            while (task := await answers.get()) is not None:
                try:
                    response = await task
                except ShuttingDown as exc:
                    await abort(context, exc)
                window.release()
                yield response
            await reader  # re-raises a failed read
        finally:
            reader.cancel()
            if task is not None:  # the answer awaited when the stream ended: closing the generator
                task.cancel()  # (GeneratorExit at the await) does not cancel it, so its request would run
            while not answers.empty():
                task = answers.get_nowait()
                if task is not None:
                    task.cancel()

    async def GetModel(self, request: pb.GetModelRequest, context: grpc.aio.ServicerContext) -> pb.ModelInfo:
        try:
            return model_info(self.predictor.info())
        except ServiceError as exc:
            await abort(context, exc)


def add_servicer(servicer: PredictorServicer, server: grpc.aio.Server) -> None:
    """What ``pb_grpc.add_PredictorServicer_to_server`` does, with `lenient` request decoding."""
    handlers = {
        "Predict": grpc.unary_unary_rpc_method_handler(
            servicer.Predict,
            request_deserializer=lenient(pb.PredictRequest),
            response_serializer=pb.PredictResponse.SerializeToString,
        ),
        "StreamPredict": grpc.stream_stream_rpc_method_handler(
            servicer.StreamPredict,
            request_deserializer=lenient(pb.StreamPredictRequest),
            response_serializer=pb.StreamPredictResponse.SerializeToString,
        ),
        "GetModel": grpc.unary_unary_rpc_method_handler(
            servicer.GetModel,
            request_deserializer=lenient(pb.GetModelRequest),
            response_serializer=pb.ModelInfo.SerializeToString,
        ),
    }
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE_NAME, handlers),))
    server.add_registered_method_handlers(SERVICE_NAME, handlers)


class ApiKeyInterceptor(grpc.aio.ServerInterceptor):
    """``nhuman.v1.Predictor`` calls need the metadata ``authorization: Bearer <key>``; health and
    reflection stay open. A refused call ends with UNAUTHENTICATED before its handler runs."""

    def __init__(self, keys: ApiKeys, metrics: Any) -> None:
        self._keys = keys
        self._metrics = metrics
        self._prefix = f"/{SERVICE_NAME}/"

    async def intercept_service(self, continuation: Any, details: grpc.HandlerCallDetails) -> Any:
        handler = await continuation(details)
        if handler is None or not details.method.startswith(self._prefix):
            return handler
        metadata = {k: v for k, v in (details.invocation_metadata or ()) if isinstance(v, str)}
        why = self._keys.check(metadata.get("authorization"))
        if why is None:
            return handler
        transport = "grpc_stream" if handler.request_streaming else "grpc"
        self._metrics.observe_request(transport, "UNAUTHENTICATED", 0.0)
        return _refusal(handler, why)


def _refusal(handler: grpc.RpcMethodHandler, message: str) -> grpc.RpcMethodHandler:
    """A handler of the same kind as ``handler`` that ends the call with UNAUTHENTICATED."""

    async def refuse(request: Any, context: grpc.aio.ServicerContext) -> None:
        await abort(context, Unauthenticated(message))

    codec = {"request_deserializer": handler.request_deserializer, "response_serializer": handler.response_serializer}
    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(refuse, **codec)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(refuse, **codec)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(refuse, **codec)
    return grpc.unary_unary_rpc_method_handler(refuse, **codec)


def create_grpc_server(
    settings: Settings, predictor: Predictor, *, reuse_port: bool = False
) -> tuple[grpc.aio.Server, health.aio.HealthServicer]:
    """An unstarted grpc.aio server with the predictor, health and reflection services (and the
    API key check when keys are configured; raises `service.auth.ConfigError` if they cannot be used).
    ``reuse_port``: one of several workers on the port; otherwise a port in use is an error."""
    keys = api_keys(settings)
    server = grpc.aio.server(
        interceptors=[ApiKeyInterceptor(keys, predictor.metrics)] if keys is not None else None,
        options=[
            ("grpc.max_receive_message_length", settings.grpc_max_receive_bytes),
            ("grpc.max_send_message_length", settings.grpc_max_send_bytes),
            ("grpc.so_reuseport", 1 if reuse_port else 0),
        ],
        maximum_concurrent_rpcs=settings.grpc_max_concurrent_rpcs,
    )
    add_servicer(PredictorServicer(settings, predictor), server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME), server
    )
    return server, health_servicer


async def set_serving(health_servicer: health.aio.HealthServicer, serving: bool) -> None:
    status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
    for name in ("", SERVICE_NAME):
        await health_servicer.set(name, status)
