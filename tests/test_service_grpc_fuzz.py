"""Fuzzing gRPC request decoding: random, mutated and raw ``PredictRequest`` bytes get an answer
or INVALID_ARGUMENT, never another error, in process and through a real grpc.aio server.

Case counts (``NHUMAN_FUZZ_GRPC_CASES`` scales them; ``benchmarks/fuzz.py`` runs thousands).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import grpc
import numpy as np
import pytest
from hypothesis import strategies as st

from service.errors import InvalidInput
from service.gen.nhuman.v1 import predictor_pb2 as pb
from service.grpc_app import Undecodable, lenient, to_query
from service.predictor import Predictor
from service.testing import RunningServer, grpc_request, running_server, scene_body
from tests.fuzzing import (
    decode_and_check,
    encoded_requests,
    fuzz_settings,
    mutated_requests,
    predict_requests,
    run_property,
)

CASES = int(os.environ.get("NHUMAN_FUZZ_GRPC_CASES", "500"))
PREDICT = "/nhuman.v1.Predictor/Predict"
STREAM = "/nhuman.v1.Predictor/StreamPredict"


@pytest.fixture(scope="module")
def predictor(artifact: Path) -> Predictor:
    predictor = Predictor(fuzz_settings(artifact, warmup=False))
    predictor.load()
    assert predictor.ready, predictor.status_message()
    return predictor


@pytest.fixture(scope="module")
def server(artifact: Path) -> Iterator[RunningServer]:
    with running_server(fuzz_settings(artifact)) as srv:
        yield srv


@pytest.fixture(scope="module")
def channel(server: RunningServer) -> Iterator[grpc.Channel]:
    with grpc.insecure_channel(server.grpc_target) as ch:
        yield ch


@pytest.mark.parametrize(
    "strategy",
    [predict_requests().map(lambda r: r.SerializeToString()), mutated_requests(), st.binary(max_size=256)],
    ids=["random_messages", "mutated_bytes", "raw_bytes"],
)
def test_decoding_and_conversion_give_an_answer_or_invalid_input_only(predictor: Predictor, strategy) -> None:
    run = run_property(strategy, lambda data: decode_and_check(data, predictor), max_examples=CASES)
    print(f"{run.cases} cases: {dict(run.outcomes)}")
    assert run.cases == CASES
    assert run.outcomes["invalid"] > 0


def test_random_messages_reach_the_model_often_enough_to_matter(predictor: Predictor) -> None:
    strategy = predict_requests().map(lambda r: r.SerializeToString())
    run = run_property(strategy, lambda data: decode_and_check(data, predictor, run_model=False), max_examples=200)
    assert run.outcomes["answered"] >= 20, run.outcomes


def test_undecodable_bytes_become_invalid_input_naming_the_request() -> None:
    message = lenient(pb.PredictRequest)(b"\x12\x05\x0a\x03\xff\xfe\xfd")  # agents[0].id is not UTF-8
    assert isinstance(message, Undecodable)
    with pytest.raises(InvalidInput) as info:
        to_query(message)
    assert info.value.field == "request"
    assert "cannot decode the nhuman.v1.PredictRequest message: String field had bad UTF-8" in info.value.message


def test_a_real_server_answers_fuzzed_bytes_with_ok_or_invalid_argument(channel: grpc.Channel) -> None:
    call = channel.unary_unary(PREDICT)  # bytes in, bytes out: no client-side encoding

    def check(data: bytes) -> str:
        try:
            raw = call(data, timeout=30)
        except grpc.RpcError as error:
            assert error.code() == grpc.StatusCode.INVALID_ARGUMENT, (error.code(), error.details(), data)
            assert ": " in error.details()
            return "invalid"
        response = pb.PredictResponse.FromString(raw)
        for p in response.predictions:
            assert len(p.samples) == p.num_samples * p.horizon * 2 and len(p.latent) == p.num_samples
            assert np.isfinite(np.asarray(p.samples)).all()
        return "answered"

    run = run_property(encoded_requests, check, max_examples=CASES // 2)
    print(f"{run.cases} cases through grpc.aio: {dict(run.outcomes)}")
    assert run.cases == CASES // 2 and run.outcomes["invalid"] > 0


def test_an_undecodable_message_on_a_stream_gets_an_error_reply_and_the_stream_goes_on(channel: grpc.Channel) -> None:
    # Before: grpc's own deserialization failed and ended the whole stream with UNKNOWN.
    stream = channel.stream_stream(STREAM)
    good = pb.StreamPredictRequest(
        request_id="good", request=grpc_request(scene_body(agents=2, plans=1, horizon=3, num_samples=2))
    ).SerializeToString()
    replies = [pb.StreamPredictResponse.FromString(r) for r in stream(iter([good, b"\xff\xff", good]), timeout=30)]
    assert [r.request_id for r in replies] == ["good", "", "good"]
    assert [r.WhichOneof("result") for r in replies] == ["prediction", "error", "prediction"]
    assert replies[1].error.code == "INVALID_ARGUMENT"
    assert replies[1].error.message.startswith("request: cannot decode the nhuman.v1.StreamPredictRequest message")


def test_an_undecodable_unary_request_gets_invalid_argument_not_unknown(channel: grpc.Channel) -> None:
    with pytest.raises(grpc.RpcError) as info:
        channel.unary_unary(PREDICT)(b"\xff\xff\xff", timeout=30)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert (
        info.value.details() == "request: cannot decode the nhuman.v1.PredictRequest message: Wire format was corrupt"
    )
