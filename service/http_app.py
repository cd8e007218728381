"""HTTP adapter: FastAPI app factory, one converter (JSON <-> `Query`/`Prediction`), one error handler.

Routes: ``POST /predict``, ``GET /healthz``, ``GET /readyz``, ``GET /model``,
``GET /metrics``, OpenAPI at ``/docs``. The body of ``/predict`` is read here (to
enforce ``max_body_bytes`` with a 413) and parsed by pydantic straight from bytes;
responses are encoded by orjson straight from numpy arrays.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Any, TypeVar

import numpy as np
import orjson
from fastapi import FastAPI, Request
from fastapi.openapi.utils import get_openapi
from fastapi.responses import Response
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.types import Receive, Scope, Send

from model.graph import MAX_COORDINATE, Agent
from service import schemas
from service.auth import CHALLENGE, INVALID, api_keys
from service.errors import (
    Code,
    DeadlineExceeded,
    InvalidInput,
    ModelFailure,
    Overloaded,
    PayloadTooLarge,
    RouteError,
    ServiceError,
    Unauthenticated,
    Unavailable,
)
from service.metrics import CONTENT_TYPE
from service.predictor import LARGE_ANSWER, MAX_SEED, Prediction, Predictor, Query, Timing, dt_range
from service.settings import Settings

# The one mapping of the error tree to HTTP (most specific class first).
HTTP_STATUS: dict[type[ServiceError], int] = {
    InvalidInput: 422,
    Unauthenticated: 401,
    PayloadTooLarge: 413,
    Overloaded: 503,
    Unavailable: 503,
    DeadlineExceeded: 504,
    ModelFailure: 500,
    ServiceError: 500,
}
# The canonical code of the router's own errors (no such route, method not allowed).
_ROUTE_STATUS = {404: Code.NOT_FOUND, 405: Code.UNIMPLEMENTED}
_DRAIN_LIMIT = 16  # read (and discard) at most this many times max_body_bytes of an oversize body
CLIENT_CLOSED = 499  # the status counted for a request whose client disconnected (nginx's convention)

log = logging.getLogger(__name__)
T = TypeVar("T")


def http_status_of(error_type: type[ServiceError]) -> int:
    for cls in error_type.__mro__:
        if cls in HTTP_STATUS:
            return HTTP_STATUS[cls]
    return 500


def http_status(error: ServiceError) -> int:
    return http_status_of(type(error))


def _json(content: Any, status: int = 200, headers: dict[str, str] | None = None) -> Response:
    return Response(
        orjson.dumps(content, option=orjson.OPT_SERIALIZE_NUMPY),
        status_code=status,
        media_type="application/json",
        headers=headers,
    )


def error_body(error: ServiceError) -> dict[str, Any]:
    """The JSON error body: the fields of ``nhuman.v1.Error`` with the same values (``status``
    as the code's name, as protobuf's JSON mapping writes an enum), except ``code``: the kind."""
    return {
        "code": error.kind,
        "message": error.message,
        "status": error.status.name,
        "kind": error.kind,
        "field": error.field,
        "reason": error.reason,
    }


def error_response(error: ServiceError) -> Response:
    body = error_body(error)
    status = http_status(error)
    headers = {"Retry-After": "1"} if status == 503 else None
    if status == 401:
        invalid = ', error="invalid_token"' if error.message == INVALID else ""
        headers = {"WWW-Authenticate": CHALLENGE + invalid}
    return _json(body, status, headers)


# Conversion --------------------------------------------------------------------------


def _field(loc: tuple[Any, ...]) -> str:
    """pydantic's ('agents', 0, 'history') -> 'agents[0].history'."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out or "body"


def _invalid(error: ValidationError) -> InvalidInput:
    first = error.errors(include_url=False)[0]
    if first["type"] == "json_invalid":
        return InvalidInput("body", f"malformed JSON: {first['msg'].removeprefix('Invalid JSON: ')}")
    return InvalidInput(_field(tuple(first["loc"])), first["msg"])


def _points(points: list[tuple[float, float]]) -> np.ndarray:
    return np.asarray(points, dtype=np.float64).reshape(-1, 2)


def parse(body: bytes) -> schemas.PredictRequest:
    """The ``/predict`` body, structurally checked; raises InvalidInput naming the field."""
    try:
        return schemas.PredictRequest.model_validate_json(body)
    except ValidationError as exc:
        raise _invalid(exc) from None


def to_query(body: bytes | schemas.PredictRequest) -> Query:
    req = parse(body) if isinstance(body, bytes) else body
    agents = [Agent(a.id, a.type, _points(a.history)) for a in req.agents]
    cond = req.conditioning
    return Query(
        agents=agents,
        dt=req.dt,
        conditioning_agent=None if cond is None else cond.agent_id,
        plans=() if cond is None else [_points(p) for p in cond.plans],
        horizon=req.horizon,
        num_samples=req.num_samples,
        most_likely=req.output == "most_likely",
        seed=req.seed,
    )


def from_prediction(prediction: Prediction, model: dict[str, Any]) -> dict[str, Any]:
    t = prediction.timing
    return {
        "model": model,
        "edges": prediction.scene.edges,
        "predictions": [
            {"agent_id": p.agent_id, "plan_index": p.plan_index, "samples": p.samples, "latent": p.latent}
            for p in prediction.scene.predictions
        ],
        "seed": prediction.seed,
        "timing": {"queue_ms": t.queue_ms, "model_ms": t.model_ms, "batch_size": t.batch_size, "total_ms": t.total_ms},
    }


def server_timing(t: Timing) -> str:
    """The body's ``timing`` as a Server-Timing header (W3C; browsers' developer tools and
    load generators read it without parsing the body): milliseconds, and the batch size."""
    durations = f"queue;dur={t.queue_ms:.3f}, model;dur={t.model_ms:.3f}, total;dur={t.total_ms:.3f}"
    return f'{durations}, batch;desc="{t.batch_size}"'


async def _read_body(request: Request, limit: int) -> bytes:
    """The body, or PayloadTooLarge; an oversize body is drained so the client reads the 413."""
    length = request.headers.get("content-length")
    too_large = PayloadTooLarge(f"larger than the limit of {limit} bytes", field="body")
    if length is not None and length.isdigit() and int(length) > _DRAIN_LIMIT * limit:
        raise too_large
    chunks: list[bytes] = []
    size = 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > _DRAIN_LIMIT * limit:
            raise too_large
        if size <= limit:
            chunks.append(chunk)
    if size > limit:
        raise too_large
    return b"".join(chunks)


async def _disconnected(request: Request) -> None:
    """Returns once the client has gone (the ASGI ``http.disconnect`` message)."""
    while (await request.receive())["type"] != "http.disconnect":
        pass


async def _unless_disconnected(request: Request, work: Awaitable[T]) -> T:
    """Await ``work`` (the body already read); if the client disconnects first, cancel it (its
    queued request is dropped before the model runs) and raise ClientDisconnect. uvicorn does
    not cancel a handler whose client went away, hence the watch on the receive channel: one
    task that cancels this one, so that the work itself runs in the handler's own task."""
    handler = asyncio.current_task()
    assert handler is not None
    state = {"waiting": True, "gone": False}

    def on_gone(watch: asyncio.Future) -> None:
        if state["waiting"] and not watch.cancelled() and watch.exception() is None:
            state["gone"] = True
            handler.cancel()

    watch = asyncio.ensure_future(_disconnected(request))
    watch.add_done_callback(on_gone)
    try:
        return await work
    except asyncio.CancelledError:
        if state["gone"] and handler.uncancel() == 0:
            raise ClientDisconnect() from None
        raise
    finally:
        state["waiting"] = False
        watch.cancel()


class _App(FastAPI):
    """FastAPI, with ``POST /predict`` handed straight to its handler (which answers every
    outcome itself, errors included), past the framework's routing and middleware stack: a
    large share of the hot path's own work on the event loop. Every other request, one under
    a root_path, and the OpenAPI description of this one go through FastAPI as usual."""

    predict_handler: Callable[[Request], Awaitable[Response]] | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        handler = self.predict_handler
        if (
            handler is not None
            and scope["type"] == "http"
            and scope["path"] == "/predict"
            and scope["method"] == "POST"
            and not scope.get("root_path")
        ):
            response = await handler(Request(scope, receive, send))
            await response(scope, receive, send)
            return
        await super().__call__(scope, receive, send)


# The app -----------------------------------------------------------------------------

_ERRORS = {
    413: {"model": schemas.ErrorBody, "description": "Body over the size limit."},
    422: {"model": schemas.ErrorBody, "description": "Bad input: the message names the field and the reason."},
    503: {"model": schemas.ErrorBody, "description": "Not ready, shutting down, or overloaded: retry later."},
    504: {"model": schemas.ErrorBody, "description": "No answer within the body's deadline_ms or the request timeout."},
    500: {"model": schemas.ErrorBody, "description": "The model call that held this request failed."},
}


def create_app(settings: Settings, predictor: Predictor) -> FastAPI:
    """The HTTP app over ``predictor``. Starts (and stops) the predictor only if nobody else did.

    Raises `service.auth.ConfigError` if the API key settings cannot be used."""
    keys = api_keys(settings)

    def authorize(request: Request) -> None:
        """Raises Unauthenticated unless the request carries a configured key (when keys are set)."""
        if keys is not None and (why := keys.check(request.headers.get("authorization"))) is not None:
            raise Unauthenticated(why)

    errors = dict(_ERRORS)
    if keys is not None:
        errors[401] = {"model": schemas.ErrorBody, "description": "No valid API key (Authorization: Bearer)."}

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        owned = await predictor.start()
        try:
            yield
        finally:
            if owned:
                predictor.begin_drain()
                await predictor.drain(settings.shutdown_grace_s)
                await predictor.stop()

    app = _App(
        title="nhuman",
        summary="Predicts where the people around a robot will go next.",
        version="1",
        lifespan=lifespan,
    )
    metrics = predictor.metrics

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError) -> Response:
        return error_response(exc)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
        body = error_body(RouteError(str(exc.detail), _ROUTE_STATUS.get(exc.status_code, Code.UNKNOWN)))
        return _json(body, exc.status_code, exc.headers)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> Response:
        return error_response(ServiceError(f"internal error: {type(exc).__name__}"))

    @app.post(
        "/predict",
        summary="Predict the futures of every agent of a scene snapshot",
        response_model=schemas.PredictResponse,
        responses=errors,
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {"application/json": {"schema": {"$ref": "#/components/schemas/PredictRequest"}}},
            }
        },
    )
    async def predict(request: Request) -> Response:
        received = time.monotonic()
        try:
            authorize(request)  # before the body is read
            body = parse(await _read_body(request, settings.max_body_bytes))
            timeout = None if body.deadline_ms is None else body.deadline_ms / 1000.0  # from `received`
            work = predictor.predict(to_query(body), timeout=timeout, received=received)
            prediction = await _unless_disconnected(request, work)
            content = from_prediction(prediction, predictor.model_ref())
            if prediction.values > LARGE_ANSWER:
                response = await asyncio.to_thread(_json, content)
            else:
                response = _json(content)
            response.headers["server-timing"] = server_timing(prediction.timing)
        except ClientDisconnect:
            response = Response(status_code=CLIENT_CLOSED)  # nobody reads it; counted as such
        except ServiceError as exc:
            response = error_response(exc)
        except Exception as exc:
            log.exception("unexpected error in POST /predict")
            response = error_response(ServiceError(f"internal error: {type(exc).__name__}"))
        if predictor.state == "draining":
            response.headers["connection"] = "close"  # clients reconnect, to another replica
        metrics.observe_request("http", str(response.status_code), time.monotonic() - received)
        return response

    app.predict_handler = predict

    @app.get("/healthz", summary="Liveness: the process answers", response_model=schemas.Status)
    async def healthz() -> Response:
        return _json({"status": "alive"})

    @app.get(
        "/readyz",
        summary="Readiness: the model is loaded and warmed up, and the server is not draining",
        response_model=schemas.Status,
        responses={503: {"model": schemas.Status, "description": "Loading, failed to load, or draining."}},
    )
    async def readyz() -> Response:
        if predictor.ready:
            return _json({"status": "ready"})
        message = None if predictor.state == "loading" else predictor.status_message()
        return _json({"status": predictor.state, "message": message}, 503)

    @app.get(
        "/model",
        summary="The served model and the request limits",
        response_model=schemas.ModelInfo,
        responses={
            503: {"model": schemas.ErrorBody, "description": "The model is not loaded (yet)."},
            **({401: errors[401]} if keys is not None else {}),
        },
    )
    async def model_info(request: Request) -> Response:
        authorize(request)
        return _json(predictor.info())

    @app.get(
        "/metrics",
        summary="Prometheus metrics",
        response_class=Response,
        responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}, "description": "Exposition"}},
    )
    async def prometheus() -> Response:
        return Response(metrics.exposition(), media_type=CONTENT_TYPE)

    def openapi() -> dict[str, Any]:
        """The schema states the limits of the settings and, once the model is loaded, its dt and
        node types (kept from then on; until then it is rebuilt on every call)."""
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = get_openapi(title=app.title, version=app.version, summary=app.summary, routes=app.routes)
        ready = predictor.ready
        config = predictor.model.config if ready else None
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        components.update(
            schemas.predict_request_schemas(
                predictor.limits(),
                max_coordinate=MAX_COORDINATE,
                max_seed=MAX_SEED,
                dt_range=None if config is None else dt_range(config.dt),
                node_types=None if config is None else config.node_types,
            )
        )
        if keys is not None:  # Swagger UI's "Authorize" button, and what a fuzzer must send
            schema["components"]["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"}}
            for path, method in (("/predict", "post"), ("/model", "get")):
                schema["paths"][path][method]["security"] = [{"bearer": []}]
        if ready:
            app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app
