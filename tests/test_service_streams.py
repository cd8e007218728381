"""Stream modes, deadlines per request and the one error model, against a real server.

The server's model is held at a gate (`service.testing.InstrumentedModel`) where a test needs
snapshots to wait, and one model call runs at a time, so that which snapshot waits, which
is superseded and which never reaches the model follows from the order of events, not from
timings. Assertions are on ids, order, counts and codes.
"""

from __future__ import annotations

import asyncio
import queue
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import grpc
import httpx
import pytest
from google.protobuf import json_format
from google.rpc import error_details_pb2
from grpc_status import rpc_status

from service.gen.nhuman.v1 import predictor_pb2 as pb
from service.gen.nhuman.v1 import predictor_pb2_grpc as pb_grpc
from service.grpc_app import NewestFirst, read_request_id
from service.predictor import Predictor
from service.settings import Settings
from service.testing import InstrumentedModel, RunningServer, grpc_request, running_server, scene_body, wait_until

STREAM = "/nhuman.v1.Predictor/StreamPredict"
MAX_REPLIES = 4  # stream_max_replies of this module's server: small, so backpressure shows


@pytest.fixture(scope="module")
def held(artifact: Path) -> Iterator[tuple[RunningServer, InstrumentedModel]]:
    model = InstrumentedModel()
    settings = Settings(
        host="127.0.0.1",
        http_port=0,
        grpc_port=0,
        model=artifact,
        warmup=False,
        model_concurrency=1,  # a held call keeps the next requests in the queue
        request_timeout_s=60.0,
        stream_max_replies=MAX_REPLIES,
    )
    with running_server(settings, Predictor(settings, loader=model.load)) as srv:
        yield srv, model


@pytest.fixture(scope="module")
def channel(held: tuple[RunningServer, InstrumentedModel]) -> Iterator[grpc.Channel]:
    with grpc.insecure_channel(held[0].grpc_target) as ch:
        yield ch


@pytest.fixture
def gate(held: tuple[RunningServer, InstrumentedModel]) -> Iterator[InstrumentedModel]:
    """The model, its gate closed for the test (and open again after it, whatever happens)."""
    model = held[1]
    model.gate.clear()
    yield model
    model.gate.set()


def body(seed: int, **changes: object) -> dict:
    return scene_body(agents=2, plans=1, horizon=3, num_samples=2, seed=seed) | changes


def message(request_id: str, seed: int, *, newest: bool = True, **changes: object) -> pb.StreamPredictRequest:
    out = pb.StreamPredictRequest(request_id=request_id, request=grpc_request(body(seed, **changes)))
    if newest:
        out.options.mode = pb.STREAM_MODE_NEWEST_FIRST
    return out


def count(srv: RunningServer, code: str, transport: str = "grpc_stream") -> float:
    registry = srv.predictor.metrics.registry
    return registry.get_sample_value("nhuman_requests_total", {"transport": transport, "code": code}) or 0.0


def ran(model: InstrumentedModel) -> set[int]:
    return {seed for call in model.seeds for seed in call}


class Stream:
    """A StreamPredict call fed from a queue, its replies gathered on a thread."""

    def __init__(self, channel: grpc.Channel, *, raw: bool = False) -> None:
        self.ticks: queue.Queue = queue.Queue()
        if raw:  # bytes in and out: messages that do not decode, decoded replies
            call = channel.stream_stream(STREAM)(iter(self.ticks.get, None), timeout=60)
        else:
            call = pb_grpc.PredictorStub(channel).StreamPredict(iter(self.ticks.get, None), timeout=60)
        self.raw = raw
        self.replies: list[pb.StreamPredictResponse] = []
        self._reader = threading.Thread(target=self._read, args=(call,))
        self._reader.start()

    def _read(self, call: Iterator) -> None:
        for reply in call:
            self.replies.append(pb.StreamPredictResponse.FromString(reply) if self.raw else reply)

    def send(self, *messages: pb.StreamPredictRequest | bytes) -> None:
        for m in messages:
            self.ticks.put(m.SerializeToString() if self.raw and not isinstance(m, bytes) else m)

    def close(self) -> list[pb.StreamPredictResponse]:
        self.ticks.put(None)
        self._reader.join(60)
        return self.replies


def outcomes(replies: list[pb.StreamPredictResponse]) -> list[tuple[str, str]]:
    return [(r.request_id, r.WhichOneof("result")) for r in replies]


# Newest first ------------------------------------------------------------------------


def test_newest_first_predicts_the_newest_waiting_snapshot_and_supersedes_the_older_in_order(held, channel, gate):
    srv, model = held
    superseded = count(srv, "SUPERSEDED")
    stream = Stream(channel)
    stream.send(message("r0", 100))
    wait_until(gate.waiting.is_set)  # r0 is in the model
    stream.send(message("r1", 101), message("r2", 102), message("r3", 103))
    wait_until(lambda: count(srv, "SUPERSEDED") == superseded + 2)
    assert stream.replies == []  # r1 and r2 are answered, behind r0 in order
    gate.gate.set()
    replies = stream.close()
    assert outcomes(replies) == [("r0", "prediction"), ("r1", "superseded"), ("r2", "superseded"), ("r3", "prediction")]
    assert [r.superseded.by_request_id for r in replies[1:3]] == ["r2", "r3"]
    assert [r.prediction.seed for r in (replies[0], replies[3])] == [100, 103]
    assert {100, 103} <= ran(model) and not {101, 102} & ran(model)


def test_newest_first_with_two_in_flight_predicts_the_two_newest_waiting_snapshots_in_one_call(held, channel, gate):
    srv, model = held
    stream = Stream(channel)
    snapshots = [message(f"g{i}", 300 + i) for i in range(4)]  # 4 replies held at most: MAX_REPLIES
    for m in snapshots:
        m.options.max_in_flight = 2
    stream.send(snapshots[0])
    wait_until(gate.waiting.is_set)  # g0 is in the model
    calls = len(model.seeds)
    superseded = count(srv, "SUPERSEDED")
    stream.send(*snapshots[1:])
    wait_until(lambda: count(srv, "SUPERSEDED") == superseded + 1)  # g1; g2 and g3, the two newest, wait
    gate.gate.set()
    replies = stream.close()
    assert outcomes(replies) == [("g0", "prediction"), ("g1", "superseded"), ("g2", "prediction"), ("g3", "prediction")]
    assert replies[1].superseded.by_request_id == "g3"
    assert sorted(model.seeds[calls:]) == [[300], [302, 303]]  # g2 and g3 together, in one call
    assert replies[2].prediction.timing.batch_size == replies[3].prediction.timing.batch_size == 2


def test_in_order_by_default_every_waiting_snapshot_is_predicted(held, channel, gate):
    srv, model = held
    stream = Stream(channel)
    stream.send(message("a0", 200, newest=False))
    wait_until(gate.waiting.is_set)
    stream.send(*(message(f"a{i}", 200 + i, newest=False) for i in (1, 2, 3)))
    wait_until(lambda: srv.predictor.metrics.registry.get_sample_value("nhuman_queue_depth") == 3)
    gate.gate.set()
    replies = stream.close()
    assert outcomes(replies) == [(f"a{i}", "prediction") for i in range(4)]
    assert {200, 201, 202, 203} <= ran(model)


def test_every_message_of_a_newest_first_stream_gets_exactly_one_reply_bad_ones_included(held, channel):
    """Good, invalid, undecodable and expired messages back to back: one reply each, in order;
    a bad one is answered with its error and supersedes nothing; the newest good one is predicted."""
    sent: list[tuple[str, str]] = []  # (request id, what it is)
    stream = Stream(channel, raw=True)
    for i in range(24):
        rid = f"m{i}"
        kind = ("good", "invalid", "good", "undecodable", "good", "expired")[i % 6]
        if kind == "good":
            stream.send(message(rid, 300 + i))
        elif kind == "invalid":
            stream.send(message(rid, 300 + i, dt=0.2))
        elif kind == "expired":
            stream.send(message(rid, 300 + i, deadline_ms=0))
        else:  # a readable id, then a request whose agent id is not UTF-8
            stream.send(
                pb.StreamPredictRequest(request_id=rid).SerializeToString() + b"\x12\x07\x12\x05\x0a\x03\xff\xfe\xfd"
            )
        sent.append((rid, kind))
    stream.send(message("last", 399))
    sent.append(("last", "good"))
    replies = stream.close()
    assert [r.request_id for r in replies] == [rid for rid, _ in sent]
    later = {rid: {r for r, k in sent[n + 1 :] if k == "good"} for n, (rid, _) in enumerate(sent)}
    for reply, (rid, kind) in zip(replies, sent, strict=True):
        result = reply.WhichOneof("result")
        if kind == "good":
            assert result in ("prediction", "superseded"), reply
            if result == "superseded":
                assert reply.superseded.by_request_id in later[rid]
        elif kind == "expired":
            assert result == "error" and reply.error.status == pb.DEADLINE_EXCEEDED, reply
        else:
            assert result == "error" and reply.error.status == pb.INVALID_ARGUMENT, reply
            assert reply.error.field == ("dt" if kind == "invalid" else "request")
    assert replies[-1].WhichOneof("result") == "prediction" and replies[-1].prediction.seed == 399


def test_a_newest_first_stream_reads_no_further_while_its_replies_wait_to_be_sent(held, channel, gate):
    """Backpressure: with the model held, the reader stops once stream_max_replies replies wait;
    the rest is read, and answered, once the model moves."""
    srv, _ = held
    superseded = count(srv, "SUPERSEDED")
    stream = Stream(channel)
    stream.send(message("b0", 400))
    wait_until(gate.waiting.is_set)
    stream.send(*(message(f"b{i}", 400 + i) for i in range(1, 10)))
    # Held: b0 in the model, b1 and b2 superseded, b3 waiting for a turn = MAX_REPLIES.
    wait_until(lambda: count(srv, "SUPERSEDED") == superseded + MAX_REPLIES - 2)
    time.sleep(0.3)  # b4 is read and waits for room: it supersedes nothing meanwhile
    assert count(srv, "SUPERSEDED") == superseded + MAX_REPLIES - 2
    gate.gate.set()
    replies = stream.close()
    assert [r.request_id for r in replies] == [f"b{i}" for i in range(10)]
    assert replies[0].WhichOneof("result") == replies[-1].WhichOneof("result") == "prediction"
    assert {r.WhichOneof("result") for r in replies} <= {"prediction", "superseded"}


def test_options_are_fixed_by_the_first_message_and_a_change_is_refused_naming_the_field(held, channel):
    stream = Stream(channel)
    changed = message("c1", 501, newest=False)
    changed.options.mode = pb.STREAM_MODE_IN_ORDER
    stream.send(message("c0", 500), changed, message("c2", 502))
    replies = stream.close()
    assert outcomes(replies) == [("c0", "prediction"), ("c1", "error"), ("c2", "prediction")]
    error = replies[1].error
    assert (error.status, error.kind, error.field) == (pb.INVALID_ARGUMENT, "invalid_argument", "options")
    assert (
        error.reason
        == "set by the stream's first message only: this stream is STREAM_MODE_NEWEST_FIRST with max_in_flight 1"
    )


def test_an_impossible_max_in_flight_is_refused_and_the_next_message_fixes_the_options(held, channel):
    stream = Stream(channel)
    wrong = message("d0", 600)
    wrong.options.max_in_flight = 99
    stream.send(wrong, message("d1", 601))
    replies = stream.close()
    assert outcomes(replies) == [("d0", "error"), ("d1", "prediction")]
    assert replies[0].error.field == "options.max_in_flight"
    assert replies[0].error.reason == "must be between 1 and 8, got 99"


def test_an_undecodable_message_carries_its_request_id_when_its_bytes_hold_one(channel):
    stream = Stream(channel, raw=True)
    readable = pb.StreamPredictRequest(request_id="broken-7").SerializeToString() + b"\x12\x02\xff"
    stream.send(readable, b"\xff\xff", message("fine", 700))
    replies = stream.close()
    assert [r.request_id for r in replies] == ["broken-7", "", "fine"]
    assert replies[0].error.field == "request" and "request_id could not be read" not in replies[0].error.reason
    assert replies[1].error.reason.endswith("; its request_id could not be read either")
    assert replies[2].WhichOneof("result") == "prediction"


# Deadlines ---------------------------------------------------------------------------


def test_a_newest_first_snapshot_whose_deadline_passes_while_it_waits_never_reaches_the_model(held, channel, gate):
    srv, model = held
    late = count(srv, "DEADLINE_EXCEEDED")
    stream = Stream(channel)
    stream.send(message("e0", 800))
    wait_until(gate.waiting.is_set)
    stream.send(message("e1", 801, deadline_ms=100))
    wait_until(lambda: count(srv, "DEADLINE_EXCEEDED") == late + 1)
    gate.gate.set()
    stream.send(message("e2", 802))
    replies = stream.close()
    assert outcomes(replies) == [("e0", "prediction"), ("e1", "error"), ("e2", "prediction")]
    assert (replies[1].error.status, replies[1].error.kind) == (pb.DEADLINE_EXCEEDED, "deadline_exceeded")
    assert 801 not in ran(model)


def test_an_in_order_snapshot_whose_deadline_passes_in_the_queue_never_reaches_the_model(held, channel, gate):
    srv, model = held
    late = count(srv, "DEADLINE_EXCEEDED")
    stream = Stream(channel)
    stream.send(message("f0", 900, newest=False))
    wait_until(gate.waiting.is_set)
    stream.send(message("f1", 901, newest=False, deadline_ms=100))
    wait_until(lambda: count(srv, "DEADLINE_EXCEEDED") == late + 1)
    gate.gate.set()
    replies = stream.close()
    assert outcomes(replies) == [("f0", "prediction"), ("f1", "error")]
    assert replies[1].error.status == pb.DEADLINE_EXCEEDED and 901 not in ran(model)


def test_http_deadline_ms_answers_504_without_running_the_model(held, gate):
    srv, model = held
    blocker = threading.Thread(target=httpx.post, args=(f"{srv.http_url}/predict",), kwargs={"json": body(1000)})
    blocker.start()
    wait_until(gate.waiting.is_set)
    late = httpx.post(f"{srv.http_url}/predict", json=body(1001, deadline_ms=100), timeout=30)
    assert late.status_code == 504
    assert late.json()["kind"] == "deadline_exceeded" and late.json()["status"] == "DEADLINE_EXCEEDED"
    gate.gate.set()
    blocker.join(60)
    expired = httpx.post(f"{srv.http_url}/predict", json=body(1002, deadline_ms=0), timeout=30)
    assert expired.status_code == 504
    assert not {1001, 1002} & ran(model) and 1000 in ran(model)
    generous = httpx.post(f"{srv.http_url}/predict", json=body(1003, deadline_ms=60_000), timeout=30)
    assert generous.status_code == 200 and generous.json()["seed"] == 1003
    negative = httpx.post(f"{srv.http_url}/predict", json=body(1004, deadline_ms=-1), timeout=30)
    assert negative.status_code == 422 and negative.json()["field"] == "deadline_ms"


def test_grpc_deadline_ms_answers_deadline_exceeded_with_its_details(channel):
    stub = pb_grpc.PredictorStub(channel)
    with pytest.raises(grpc.RpcError) as err:
        stub.Predict(grpc_request(body(1100, deadline_ms=0)), timeout=30)
    assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    error = unpack(rpc_status.from_call(err.value), pb.Error)
    assert (error.status, error.kind, error.HasField("field")) == (pb.DEADLINE_EXCEEDED, "deadline_exceeded", False)
    assert stub.Predict(grpc_request(body(1101, deadline_ms=60_000)), timeout=30).seed == 1101


# One error model ---------------------------------------------------------------------


def unpack(status, message_type):
    for detail in status.details:
        if detail.Is(message_type.DESCRIPTOR):
            out = message_type()
            detail.Unpack(out)
            return out
    raise AssertionError(f"no {message_type.DESCRIPTOR.full_name} in the status details")


def test_an_error_has_the_same_status_kind_field_and_reason_over_http_unary_grpc_and_a_stream(held, channel):
    srv, _ = held
    bad = body(1200)
    bad["agents"][1]["type"] = "CAR"
    http = httpx.post(f"{srv.http_url}/predict", json=bad, timeout=30)
    assert http.status_code == 422
    with pytest.raises(grpc.RpcError) as err:
        pb_grpc.PredictorStub(channel).Predict(grpc_request(bad), timeout=30)
    status = rpc_status.from_call(err.value)
    unary = unpack(status, pb.Error)
    stream = Stream(channel)
    stream.send(pb.StreamPredictRequest(request_id="x", request=grpc_request(bad)))
    (reply,) = stream.close()
    assert reply.error == unary
    assert (unary.code, unary.status, unary.kind) == ("INVALID_ARGUMENT", pb.INVALID_ARGUMENT, "invalid_argument")
    assert unary.field == "agents[1].type" and unary.message == f"{unary.field}: {unary.reason}"
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and err.value.details() == unary.message
    # The HTTP body is the same message in protobuf's JSON mapping, but for `code` (the kind).
    body_json = http.json()
    assert body_json["code"] == unary.kind
    assert json_format.ParseDict({**body_json, "code": unary.code}, pb.Error()) == unary
    # Standard details for clients in any language.
    violation = unpack(status, error_details_pb2.BadRequest).field_violations[0]
    assert (violation.field, violation.description) == (unary.field, unary.reason)
    info = unpack(status, error_details_pb2.ErrorInfo)
    assert (info.reason, info.domain, dict(info.metadata)) == ("INVALID_ARGUMENT", "nhuman", {"field": unary.field})


def test_an_unknown_route_answers_the_same_error_body(held):
    assert httpx.get(f"{held[0].http_url}/nowhere", timeout=30).json() == {
        "code": "http_error",
        "message": "Not Found",
        "status": "NOT_FOUND",
        "kind": "http_error",
        "field": None,
        "reason": "Not Found",
    }


def test_the_error_codes_are_the_canonical_grpc_codes():
    from service.errors import Code

    for code in grpc.StatusCode:
        number, _ = code.value
        assert Code(number).name == code.name == pb.Code.Name(number)


# The pieces, without a server --------------------------------------------------------


def test_newest_first_turns_keep_only_the_newest_waiter():
    async def run() -> list:
        turns = NewestFirst(depth=1)
        assert await turns.turn("a") is None  # a runs
        b = asyncio.ensure_future(turns.turn("b"))
        await asyncio.sleep(0)
        c = asyncio.ensure_future(turns.turn("c"))
        await asyncio.sleep(0)
        assert await b == "c"  # b superseded by c at once, a still running
        assert not c.done()
        turns.done()  # a leaves the model: c takes its turn
        assert await c is None and turns.running == 1
        d = asyncio.ensure_future(turns.turn("d"))
        await asyncio.sleep(0)
        d.cancel()  # its deadline passed while it waited
        await asyncio.gather(d, return_exceptions=True)
        turns.done()  # c leaves: nobody waits
        assert turns.running == 0 and await turns.turn("e") is None
        return [turns.running]

    assert asyncio.run(run()) == [1]


def test_newest_first_turns_of_depth_two_keep_the_two_newest_and_release_them_together():
    async def run() -> None:
        turns = NewestFirst(depth=2)
        assert await turns.turn("a") is None  # the stream was idle: a goes at once
        waiting = {}
        for rid in "bcd":
            waiting[rid] = asyncio.ensure_future(turns.turn(rid))
            await asyncio.sleep(0)
        assert await waiting["b"] == "d"  # b superseded when d came: c and d are the two newest
        assert not waiting["c"].done() and not waiting["d"].done()
        turns.done()  # a's call ends: c and d go together
        assert await waiting["c"] is None and await waiting["d"] is None and turns.running == 2
        e = asyncio.ensure_future(turns.turn("e"))
        await asyncio.sleep(0)
        turns.done()  # c leaves; d is still in the call, so e still waits
        await asyncio.sleep(0)
        assert not e.done()
        turns.done()
        assert await e is None and turns.running == 1

    asyncio.run(run())


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        (pb.StreamPredictRequest(request_id="ok").SerializeToString() + b"\x12\x02\xff", "ok"),
        (b"\x12\x02\xff", None),  # no id before the bytes break
        (b"\x0a\x02\xff\xfe", None),  # an id that is not UTF-8
        (b"\x0a\x05abc", None),  # cut short
        (pb.StreamPredictRequest(request_id="").SerializeToString() + b"\xff", None),
    ],
)
def test_read_request_id_reads_what_the_bytes_hold_before_they_break(data, expected):
    assert read_request_id(data) == expected
