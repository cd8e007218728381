"""The clients without a network: httpx.MockTransport at the transport seam, conversions, retry, API surface."""

from __future__ import annotations

import ast
import asyncio
import json
import types
from collections.abc import Callable
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest

import clients
from clients import (
    Agent,
    AsyncClient,
    AsyncGrpcClient,
    Client,
    GrpcClient,
    InvalidRequest,
    ModelInfo,
    Prediction,
    Retry,
    ServerError,
    Snapshot,
    Timeout,
    Unavailable,
)
from clients._proto.nhuman.v1 import predictor_pb2 as pb
from clients.grpc import error_for, from_response, to_request

ROOT = Path(__file__).resolve().parent.parent
FAST = Retry(attempts=3, backoff=0.0, jitter=0.0)


def snapshot(**changes: object) -> Snapshot:
    base = Snapshot(
        agents=[
            Agent("p1", "PEDESTRIAN", [[1.0, 2.0], [1.2, 2.1], [1.4, 2.2]]),
            Agent("robot", "PEDESTRIAN", [[3.0, 2.0], [3.0, 2.3], [3.0, 2.6]]),
        ],
        dt=0.4,
        conditioning_agent="robot",
        plans=[[[3.0, 2.9], [3.0, 3.2]], [[3.3, 2.6], [3.6, 2.6]]],
        horizon=2,
        num_samples=3,
        seed=7,
    )
    return base.replace(**changes)


def answer(samples: int = 3, horizon: int = 2) -> dict:
    """A /predict answer in the wire contract's shape, for agent p1 under two plans."""
    rng = np.random.default_rng(0)
    return {
        "model": {"name": "m", "version": "1", "dt": 0.4, "horizon": 12, "node_types": ["PEDESTRIAN"]},
        "edges": [["p1", "robot"]],
        "predictions": [
            {
                "agent_id": "p1",
                "plan_index": k,
                "samples": rng.normal(size=(samples, horizon, 2)).tolist(),
                "latent": list(range(samples)),
            }
            for k in range(2)
        ],
        "seed": 7,
        "timing": {"queue_ms": 0.1, "model_ms": 2.0, "batch_size": 1, "total_ms": 2.5},
    }


def mock(handler: Callable[[httpx.Request], httpx.Response]) -> Client:
    return Client("http://nhuman.test", retry=FAST, transport=httpx.MockTransport(handler))


# Surface -----------------------------------------------------------------------------


def test_all_names_exactly_the_public_api() -> None:
    assert sorted(clients.__all__) == sorted(set(clients.__all__))
    for name in clients.__all__:
        assert getattr(clients, name) is not None
    public = {n for n in vars(clients) if not n.startswith("_") and n[0].isupper()}
    assert public == set(clients.__all__)


def test_clients_import_no_first_party_package_but_clients_and_no_torch() -> None:
    first_party = {p.name for p in ROOT.iterdir() if p.is_dir() and (p / "__init__.py").exists()} | {"examples"}
    forbidden = (first_party - {"clients"}) | {"torch"}
    assert {"model", "service", "training"} <= forbidden
    offenders = []
    for path in sorted((ROOT / "clients").rglob("*.py")):  # the generated gRPC code included
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            offenders += [f"{path.relative_to(ROOT)}: {n}" for n in names if n.split(".")[0] in forbidden]
    assert offenders == []


def test_every_option_of_the_clients_is_keyword_only() -> None:
    import inspect

    for cls in (clients.Client, clients.AsyncClient, clients.GrpcClient, clients.AsyncGrpcClient):
        params = list(inspect.signature(cls.__init__).parameters.values())[2:]  # self, url/target
        assert params and all(p.kind is inspect.Parameter.KEYWORD_ONLY for p in params), cls


# Conversions -------------------------------------------------------------------------


def test_snapshot_json_uses_the_wire_contract_field_names() -> None:
    body = snapshot().to_json()
    assert set(body) == {"dt", "agents", "conditioning", "horizon", "num_samples", "output", "seed"}
    assert body["agents"][0] == {"id": "p1", "type": "PEDESTRIAN", "history": [[1.0, 2.0], [1.2, 2.1], [1.4, 2.2]]}
    assert body["conditioning"] == {"agent_id": "robot", "plans": [[[3.0, 2.9], [3.0, 3.2]], [[3.3, 2.6], [3.6, 2.6]]]}
    assert Snapshot.from_json(body).to_json() == body


def test_snapshot_leaves_unset_options_to_the_server() -> None:
    body = snapshot(conditioning_agent=None, plans=(), horizon=None, num_samples=None, seed=None).to_json()
    assert set(body) == {"dt", "agents", "output"}


def test_snapshot_rejects_positions_that_are_not_pairs() -> None:
    with pytest.raises(ValueError, match="history"):
        Agent("p", "PEDESTRIAN", [[1.0, 2.0, 3.0]])


def test_prediction_from_json_gives_samples_shaped_samples_by_horizon_by_two() -> None:
    p = Prediction.from_json(answer(samples=3, horizon=2))
    assert [x.samples.shape for x in p.predictions] == [(3, 2, 2), (3, 2, 2)]
    assert p.predictions[0].latent.dtype == np.int64
    assert p.samples(plan_index=1).shape == (1, 3, 2, 2)
    assert p.plan_indices == [0, 1]
    assert p.edges == (("p1", "robot"),)


def test_grpc_conversion_round_trips_the_same_prediction_as_json() -> None:
    from clients._proto.nhuman.v1 import predictor_pb2 as pb

    body = answer()
    response = pb.PredictResponse(
        model=pb.ModelRef(**body["model"]),
        edges=[pb.Edge(a=a, b=b) for a, b in body["edges"]],
        seed=7,
        timing=pb.Timing(**body["timing"]),
    )
    for p in body["predictions"]:
        response.predictions.add(
            agent_id=p["agent_id"],
            plan_index=p["plan_index"],
            num_samples=3,
            horizon=2,
            samples=np.ravel(p["samples"]).tolist(),
            latent=p["latent"],
        )
    from_grpc, from_json = from_response(response), Prediction.from_json(body)
    np.testing.assert_allclose(from_grpc.samples(0), from_json.samples(0), atol=1e-6)  # float32 on the wire
    assert from_grpc.edges == from_json.edges and from_grpc.plan_indices == [0, 1]


def test_grpc_request_carries_every_field_of_the_snapshot() -> None:
    request = to_request(snapshot())
    assert [a.id for a in request.agents] == ["p1", "robot"]
    assert (request.dt, request.horizon, request.num_samples, request.seed) == (0.4, 2, 3, 7)
    assert [(q.x, q.y) for q in request.conditioning.plans[1].points] == [(3.3, 2.6), (3.6, 2.6)]
    assert not to_request(snapshot(seed=None)).HasField("seed")


def test_grpc_status_names_map_onto_the_error_tree() -> None:
    invalid = error_for("INVALID_ARGUMENT", "agents[0].type: unknown type 'CAR'")
    assert isinstance(invalid, InvalidRequest) and invalid.field == "agents[0].type"
    assert isinstance(error_for("RESOURCE_EXHAUSTED", "queue full"), Unavailable)
    assert isinstance(error_for("DEADLINE_EXCEEDED", "late"), Timeout)
    assert isinstance(error_for("INTERNAL", "boom"), ServerError)


# HTTP over the mock transport --------------------------------------------------------


def test_predict_posts_the_snapshot_json_and_parses_the_answer() -> None:
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return httpx.Response(200, json=answer())

    with mock(handler) as client:
        prediction = client.predict(snapshot())
    assert seen[0].method == "POST" and seen[0].url.path == "/predict"
    assert json.loads(seen[0].content) == snapshot().to_json()
    assert prediction.seed == 7 and prediction.timing.batch_size == 1


def test_predict_accepts_a_plain_json_body() -> None:
    with mock(lambda r: httpx.Response(200, json=answer())) as client:
        assert client.predict(snapshot().to_json()).model.name == "m"


def test_predict_retries_503_with_backoff_then_succeeds() -> None:
    statuses = iter([503, 503, 200])

    def handler(request: httpx.Request) -> httpx.Response:
        status = next(statuses)
        return httpx.Response(status, json=answer() if status == 200 else {"code": "overloaded", "message": "busy"})

    with mock(handler) as client:
        assert client.predict(snapshot()).seed == 7
    assert next(statuses, None) is None


def test_predict_raises_unavailable_when_503_outlasts_the_retries() -> None:
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(1)
        return httpx.Response(503, json={"code": "overloaded", "message": "queue full"}, headers={"Retry-After": "0"})

    with mock(handler) as client, pytest.raises(Unavailable, match="queue full") as info:
        client.predict(snapshot())
    assert len(calls) == FAST.attempts and info.value.status == 503


def test_predict_does_not_retry_a_rejected_snapshot() -> None:
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(1)
        body = {"code": "invalid_argument", "message": "dt: must be 0.4", "field": "dt", "reason": "must be 0.4"}
        return httpx.Response(422, json=body)

    with mock(handler) as client, pytest.raises(InvalidRequest) as info:
        client.predict(snapshot())
    assert (info.value.field, info.value.reason, len(calls)) == ("dt", "must be 0.4", 1)


def test_predict_turns_a_client_timeout_into_timeout() -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        raise httpx.ReadTimeout("slow", request=request)

    with mock(handler) as client, pytest.raises(Timeout):
        client.predict(snapshot())


def test_predict_retries_refused_connections_then_raises_unavailable() -> None:
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(1)
        raise httpx.ConnectError("refused", request=request)

    with mock(handler) as client, pytest.raises(Unavailable):
        client.predict(snapshot())
    assert len(calls) == FAST.attempts


def test_a_500_or_a_non_json_answer_is_a_server_error() -> None:
    with mock(lambda r: httpx.Response(500, text="oops")) as client, pytest.raises(ServerError):
        client.predict(snapshot())
    with mock(lambda r: httpx.Response(200, text="<html>")) as client, pytest.raises(ServerError):
        client.predict(snapshot())


def test_probes_report_status_without_raising() -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(200 if request.url.path == "/healthz" else 503, json={"status": "x"})

    with mock(handler) as client:
        assert client.healthy() and not client.ready()
        with pytest.raises(Unavailable, match="not ready"):
            client.wait_ready(timeout=0.05, interval=0.01)


def test_async_client_predicts_and_retries_like_the_sync_one() -> None:
    statuses = iter([503, 200])

    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(next(statuses), json=answer())

    async def run() -> Prediction:
        async with AsyncClient("http://nhuman.test", retry=FAST, transport=httpx.MockTransport(handler)) as client:
            return await client.predict(snapshot())

    assert asyncio.run(run()).samples(0).shape == (1, 3, 2, 2)


# Retry policy -------------------------------------------------------------------------


def test_retry_delays_double_and_stop_at_the_cap() -> None:
    retry = Retry(attempts=6, backoff=0.1, multiplier=2.0, max_backoff=0.5, jitter=0.0)
    assert [retry.delay(n) for n in range(1, 6)] == pytest.approx([0.1, 0.2, 0.4, 0.5, 0.5])


def test_retry_after_lengthens_a_wait_but_never_past_the_cap() -> None:
    retry = Retry(backoff=0.1, max_backoff=0.5, jitter=0.0)
    assert retry.delay(1, retry_after=0.3) == pytest.approx(0.3)
    assert retry.delay(1, retry_after=30) == pytest.approx(0.5)


def test_retry_jitter_only_shortens_a_wait() -> None:
    retry = Retry(backoff=0.2, jitter=0.5)
    assert all(0.1 <= retry.delay(1) <= 0.2 for _ in range(50))


def test_retry_refuses_fewer_than_one_attempt() -> None:
    with pytest.raises(ValueError, match="attempts"):
        Retry(attempts=0)


def test_importing_the_clients_and_their_command_line_loads_no_torch_model_or_service() -> None:
    import subprocess
    import sys

    code = (
        "import sys, clients, clients.cli; "
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'model', 'service', 'training'}))"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"


def test_model_info_reads_what_it_knows_of_a_newer_or_older_server() -> None:
    limits = {
        "max_agents": 256,
        "max_plans": 16,
        "max_samples": 1000,
        "max_horizon": 100,
        "max_history_points": 1000,
        "max_output_points": 10**7,
    }
    body = {
        "name": "pedestrians",
        "version": "1",
        "dt": 0.4,
        "horizon": 12,
        "history_length": 8,
        "node_types": ["PEDESTRIAN"],
        "edge_radius": 3.0,
        "parameters": 100,
        "precision": "float32",
        "limits": limits,
    }
    older = ModelInfo.from_json(body)  # before servers said which decoder serves
    assert older.decoder == "" and older.limits.max_agents == 256
    assert older.most_likely == ""
    newer = ModelInfo.from_json({**body, "decoder": "native", "most_likely": "expected", "field_of_tomorrow": 1})
    assert newer.decoder == "native" and newer.node_types == ("PEDESTRIAN",) and newer.most_likely == "expected"


# The error model, deadlines and stream options ------------------------------------------


def test_http_errors_carry_the_servers_status_kind_field_and_reason() -> None:
    import grpc

    body = {
        "code": "invalid_argument",
        "message": "dt: must be 0.4",
        "status": "INVALID_ARGUMENT",
        "kind": "invalid_argument",
        "field": "dt",
        "reason": "must be 0.4",
    }
    with mock(lambda r: httpx.Response(422, json=body)) as client, pytest.raises(InvalidRequest) as info:
        client.predict(snapshot())
    e = info.value
    assert (e.grpc_code, e.code, e.field, e.reason, e.status) == (
        grpc.StatusCode.INVALID_ARGUMENT,
        "invalid_argument",
        "dt",
        "must be 0.4",
        422,
    )
    busy = {"code": "overloaded", "message": "full", "status": "RESOURCE_EXHAUSTED", "kind": "overloaded"}
    with mock(lambda r: httpx.Response(503, json=busy)) as client, pytest.raises(Unavailable) as info:
        client.predict(snapshot())
    assert (info.value.grpc_code, info.value.code) == (grpc.StatusCode.RESOURCE_EXHAUSTED, "overloaded")
    older = {"code": "deadline_exceeded", "message": "late"}  # a server without `status`: from the HTTP status
    with mock(lambda r: httpx.Response(504, json=older)) as client, pytest.raises(Timeout) as info:
        client.predict(snapshot())
    assert info.value.grpc_code == grpc.StatusCode.DEADLINE_EXCEEDED and info.value.reason == "late"


def test_grpc_error_replies_map_onto_the_same_tree_with_their_fields() -> None:
    import grpc

    from clients._proto.nhuman.v1 import predictor_pb2 as pb
    from clients.grpc import from_error

    error = pb.Error(
        code="INVALID_ARGUMENT",
        message="agents[0].type: unknown",
        status=pb.INVALID_ARGUMENT,
        kind="invalid_argument",
        field="agents[0].type",
        reason="unknown",
    )
    e = from_error(error)
    assert isinstance(e, InvalidRequest)
    assert (e.grpc_code, e.code, e.field, e.reason) == (
        grpc.StatusCode.INVALID_ARGUMENT,
        "invalid_argument",
        *("agents[0].type", "unknown"),
    )
    busy = from_error(pb.Error(status=pb.RESOURCE_EXHAUSTED, kind="overloaded", message="full", reason="full"))
    assert isinstance(busy, Unavailable) and busy.code == "overloaded" and busy.field is None
    older = from_error(pb.Error(code="DEADLINE_EXCEEDED", message="late"))  # code text alone
    assert isinstance(older, Timeout) and older.grpc_code == grpc.StatusCode.DEADLINE_EXCEEDED
    newer = from_error(pb.Error(code="INTERNAL", status=99, message="?"))  # a code this client does not know
    assert isinstance(newer, ServerError) and newer.status == "INTERNAL"


def test_a_message_too_large_is_an_invalid_request_not_retried_but_an_overloaded_server_is() -> None:
    from clients.grpc import _retryable

    busy = error_for("RESOURCE_EXHAUSTED", "server overloaded", kind="overloaded")
    assert isinstance(busy, Unavailable) and _retryable(busy)
    # The server's refusal (its kind) and gRPC's own check of what the server receives (its
    # message alone, as grpcio words it): HTTP's 413, the message kept whole as the reason.
    ours = error_for("RESOURCE_EXHAUSTED", "request: too big", kind="payload_too_large", reason="too big")
    theirs = error_for("RESOURCE_EXHAUSTED", "SERVER: Received message larger than max (4000 vs. 1024)")
    for large in (ours, theirs):
        assert isinstance(large, InvalidRequest) and not _retryable(large)
        assert (large.code, large.status) == ("payload_too_large", "RESOURCE_EXHAUSTED")
    assert (theirs.field, theirs.reason) == (None, "SERVER: Received message larger than max (4000 vs. 1024)")
    assert ours.reason == "too big"
    # An answer over the server's send limit or the client's receive limit: not the request's
    # size, and no retry makes it smaller.
    for answer_too_large in (
        "SERVER: Sent message larger than max (5000 vs. 2048)",
        "Stream removed (CLIENT: Received message larger than max (1500 vs. 100))",
    ):
        error = error_for("RESOURCE_EXHAUSTED", answer_too_large)
        assert isinstance(error, Unavailable) and not _retryable(error), answer_too_large


class _FailedCall(grpc.RpcError):
    """A failed unary call as grpcio raises it: code, details and the rich status in the trailers."""

    def __init__(self, code: grpc.StatusCode, message: str, retry_s: float | None = None) -> None:
        from google.protobuf import duration_pb2
        from google.rpc import error_details_pb2, status_pb2
        from grpc_status import rpc_status

        status = status_pb2.Status(code=code.value[0], message=message)
        kind = "overloaded" if code == grpc.StatusCode.RESOURCE_EXHAUSTED else code.name.lower()
        status.details.add().Pack(pb.Error(status=code.value[0], kind=kind, message=message, reason=message))
        if retry_s is not None:
            delay = duration_pb2.Duration(seconds=int(retry_s), nanos=round(retry_s % 1 * 1e9))
            status.details.add().Pack(error_details_pb2.RetryInfo(retry_delay=delay))
        self._status = rpc_status.to_status(status)

    def code(self) -> grpc.StatusCode:
        return self._status.code

    def details(self) -> str:
        return self._status.details

    def trailing_metadata(self) -> tuple:
        return self._status.trailing_metadata


def test_grpc_retries_wait_as_long_as_the_servers_retry_info_asks(monkeypatch) -> None:
    from clients import grpc as client_grpc

    waits: list[float] = []
    monkeypatch.setattr(client_grpc, "time", types.SimpleNamespace(sleep=waits.append))  # this module's sleeps only
    failures = iter(
        [
            _FailedCall(grpc.StatusCode.RESOURCE_EXHAUSTED, "full", retry_s=0.25),
            _FailedCall(grpc.StatusCode.UNAVAILABLE, "starting"),  # no RetryInfo: the backoff alone
        ]
    )

    def method(request, timeout=None, metadata=None):
        failure = next(failures, None)
        if failure is not None:
            raise failure
        return "answer"

    retry = Retry(attempts=3, backoff=0.01, multiplier=2.0, max_backoff=1.0, jitter=0.0)
    client = GrpcClient("127.0.0.1:1", retry=retry)
    try:
        assert client._unary(method, None, None) == "answer"
    finally:
        client.close()
    assert waits == [0.25, 0.02]


def test_async_grpc_retries_take_the_retry_info_too(monkeypatch) -> None:
    from clients import grpc as client_grpc

    waits: list[float] = []

    async def sleep(seconds: float) -> None:
        waits.append(seconds)

    monkeypatch.setattr(client_grpc, "asyncio", types.SimpleNamespace(sleep=sleep))  # this module's sleeps only
    failures = iter([_FailedCall(grpc.StatusCode.UNAVAILABLE, "draining", retry_s=1.0)])

    async def method(request, timeout=None, metadata=None):
        failure = next(failures, None)
        if failure is not None:
            raise failure
        return "answer"

    async def main() -> str:
        client = AsyncGrpcClient("127.0.0.1:1", retry=Retry(attempts=2, backoff=0.01, jitter=0.0))
        try:
            return await client._unary(method, None, None)
        finally:
            await client.close()

    assert asyncio.run(main()) == "answer"
    assert waits == [1.0]


def test_deadline_ms_goes_into_the_body_and_the_request_unless_the_snapshot_sets_one() -> None:
    seen: list[dict] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(json.loads(request.content))
        return httpx.Response(200, json=answer())

    with mock(handler) as client:
        client.predict(snapshot(), deadline_ms=80)
        client.predict(snapshot(deadline_ms=20), deadline_ms=80)
        client.predict(snapshot())
    assert [b.get("deadline_ms") for b in seen] == [80, 20, None]
    assert to_request(snapshot(), deadline_ms=80).deadline_ms == 80
    assert to_request(snapshot(deadline_ms=20), deadline_ms=80).deadline_ms == 20
    assert not to_request(snapshot()).HasField("deadline_ms")
    assert Snapshot.from_json(snapshot(deadline_ms=5).to_json()).deadline_ms == 5


def test_stream_options_ride_on_every_message_and_only_when_asked() -> None:
    from clients._proto.nhuman.v1 import predictor_pb2 as pb
    from clients.grpc import _stream_messages, stream_options

    newest = list(_stream_messages([snapshot(), ("x", snapshot())], stream_options(True, None), 50))
    assert [m.request_id for m in newest] == ["0", "x"]
    assert all(m.options.mode == pb.STREAM_MODE_NEWEST_FIRST and m.request.deadline_ms == 50 for m in newest)
    assert not newest[0].options.HasField("max_in_flight")
    assert stream_options(False, 2).max_in_flight == 2 and stream_options(False, 2).mode == pb.STREAM_MODE_IN_ORDER
    plain = list(_stream_messages([snapshot()], stream_options(False, None), None))
    assert not plain[0].HasField("options") and not plain[0].request.HasField("deadline_ms")


def test_a_superseded_reply_names_the_newer_snapshot_and_result_raises() -> None:
    from clients import Superseded
    from clients._proto.nhuman.v1 import predictor_pb2 as pb
    from clients.grpc import _reply

    reply = _reply(pb.StreamPredictResponse(request_id="a", superseded=pb.Superseded(by_request_id="b")))
    assert reply.request_id == "a" and reply.superseded and not reply.ok and reply.prediction is None
    with pytest.raises(Superseded) as info:
        reply.result()
    assert (info.value.request_id, info.value.by_request_id, info.value.code) == ("a", "b", "superseded")
