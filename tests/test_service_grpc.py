"""gRPC: Predict, StreamPredict, GetModel, health, reflection, deadlines, errors, against a real server."""

from __future__ import annotations

from collections.abc import Iterator

import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from service.gen.nhuman.v1 import predictor_pb2 as pb
from service.gen.nhuman.v1 import predictor_pb2_grpc as pb_grpc
from service.grpc_app import packed_samples
from service.settings import Settings
from service.testing import RunningServer, export_test_model, grpc_request, running_server, scene_body


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningServer]:
    artifact = export_test_model(tmp_path_factory.mktemp("model") / "test.pt")
    settings = Settings(host="127.0.0.1", http_port=0, grpc_port=0, model=artifact, max_body_bytes=64_000)
    with running_server(settings) as srv:
        yield srv


@pytest.fixture(scope="module")
def channel(server: RunningServer) -> Iterator[grpc.Channel]:
    with grpc.insecure_channel(server.grpc_target) as ch:
        yield ch


@pytest.fixture(scope="module")
def stub(channel: grpc.Channel) -> pb_grpc.PredictorStub:
    return pb_grpc.PredictorStub(channel)


def small_body(**changes: object) -> dict:
    body = scene_body(agents=3, plans=2, horizon=4, num_samples=5)
    body.update(changes)
    return body


def samples(p: pb.AgentPrediction) -> np.ndarray:
    return np.asarray(p.samples, dtype=np.float32).reshape(p.num_samples, p.horizon, 2)


def test_predict_returns_samples_for_every_agent_and_plan(stub: pb_grpc.PredictorStub) -> None:
    response = stub.Predict(grpc_request(small_body()), timeout=30)
    assert response.model.name == "test" and list(response.model.node_types) == ["PEDESTRIAN"]
    got = [(p.agent_id, p.plan_index) for p in response.predictions]
    assert got == [(f"p{i}", k) for i in range(3) for k in range(2)]
    for p in response.predictions:
        assert samples(p).shape == (5, 4, 2) and len(p.latent) == 5
    assert response.seed == 7 and response.timing.batch_size >= 1


def test_predict_unconditioned_leaves_plan_index_unset(stub: pb_grpc.PredictorStub) -> None:
    response = stub.Predict(grpc_request(scene_body(agents=2, plans=0, horizon=3, num_samples=2)), timeout=30)
    assert not any(p.HasField("plan_index") for p in response.predictions)


def test_get_model_reports_metadata_and_limits(stub: pb_grpc.PredictorStub) -> None:
    info = stub.GetModel(pb.GetModelRequest(), timeout=10)
    assert (info.dt, info.horizon, info.history_length) == (pytest.approx(0.4), 12, 8)
    assert info.limits.max_samples == 1000 and info.parameters > 0


def test_stream_answers_100_snapshots_in_order_tagged_with_their_ids(stub: pb_grpc.PredictorStub) -> None:
    def requests() -> Iterator[pb.StreamPredictRequest]:
        for i in range(100):
            body = scene_body(agents=2, plans=1, horizon=3, num_samples=2, seed=i, rng_seed=i)
            yield pb.StreamPredictRequest(request_id=f"tick-{i}", request=grpc_request(body))

    responses = list(stub.StreamPredict(requests(), timeout=60))
    assert [r.request_id for r in responses] == [f"tick-{i}" for i in range(100)]
    assert all(r.WhichOneof("result") == "prediction" for r in responses)
    assert [r.prediction.seed for r in responses] == list(range(100))


def test_stream_answers_a_bad_snapshot_with_an_error_and_keeps_going(stub: pb_grpc.PredictorStub) -> None:
    good = grpc_request(small_body())
    bad = grpc_request(small_body(dt=0.2))
    messages = [pb.StreamPredictRequest(request_id=str(i), request=r) for i, r in enumerate([good, bad, good])]
    responses = list(stub.StreamPredict(iter(messages), timeout=30))
    assert [r.WhichOneof("result") for r in responses] == ["prediction", "error", "prediction"]
    assert responses[1].error.code == "INVALID_ARGUMENT"
    assert responses[1].error.message.startswith("dt: must equal the model's dt of 0.4 s")


def test_health_is_serving_and_reflection_lists_the_services(channel: grpc.Channel) -> None:
    health = health_pb2_grpc.HealthStub(channel)
    for service in ("", "nhuman.v1.Predictor"):
        status = health.Check(health_pb2.HealthCheckRequest(service=service), timeout=10).status
        assert status == health_pb2.HealthCheckResponse.SERVING
    reflection = reflection_pb2_grpc.ServerReflectionStub(channel)
    request = reflection_pb2.ServerReflectionRequest(list_services="")
    (answer,) = list(reflection.ServerReflectionInfo(iter([request]), timeout=10))
    names = {s.name for s in answer.list_services_response.service}
    assert {"nhuman.v1.Predictor", "grpc.health.v1.Health"} <= names


def test_an_expired_deadline_gets_deadline_exceeded(stub: pb_grpc.PredictorStub) -> None:
    with pytest.raises(grpc.RpcError) as err:
        stub.Predict(grpc_request(scene_body(num_samples=1000)), timeout=0.001)
    assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert stub.Predict(grpc_request(small_body()), timeout=30).seed == 7  # still serving


BAD = [
    ("missing_dt", lambda b: b.pop("dt")),
    ("wrong_dt", lambda b: b.update(dt=0.1)),
    ("empty_scene", lambda b: (b.update(agents=[]), b.pop("conditioning"))),
    ("unknown_type", lambda b: b["agents"][1].update(type="CAR")),
    ("duplicate_ids", lambda b: b["agents"][1].update(id="p0")),
    ("unknown_cond_agent", lambda b: b["conditioning"].update(agent_id="ghost")),
    ("plan_too_short", lambda b: b["conditioning"]["plans"][1].pop()),
    ("zero_point_history", lambda b: b["agents"][2].update(history=[])),
    ("nan_history", lambda b: b["agents"][0]["history"].append([float("nan"), 1.0])),
    ("inf_plan", lambda b: b["conditioning"]["plans"][0].__setitem__(0, [float("inf"), 1.0])),
    ("too_many_samples", lambda b: b.update(num_samples=1001)),
    ("too_many_plans", lambda b: b["conditioning"].update(plans=b["conditioning"]["plans"] * 9)),
    ("seed_too_large", lambda b: b.update(seed=2**63)),
]


@pytest.mark.parametrize(("name", "change"), BAD, ids=[b[0] for b in BAD])
def test_bad_input_gets_invalid_argument_with_the_http_message(
    server: RunningServer, stub: pb_grpc.PredictorStub, name, change
) -> None:
    body = small_body()
    change(body)
    with pytest.raises(grpc.RpcError) as err:
        stub.Predict(grpc_request(body), timeout=30)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    if name not in ("nan_history", "inf_plan"):  # JSON has no NaN literal in the standard: HTTP reads them elsewhere
        http = httpx.post(f"{server.http_url}/predict", json=body, timeout=30)
        assert http.status_code == 422
        assert err.value.details() == http.json()["message"]
    else:
        assert "NaN or infinite" in err.value.details()


def test_a_message_over_the_size_limit_is_refused_and_the_server_keeps_serving(stub: pb_grpc.PredictorStub) -> None:
    body = small_body()
    body["agents"][0]["history"] = [[1.0, 2.0]] * 5000  # ~ 110 kB > 64 kB
    with pytest.raises(grpc.RpcError) as err:
        stub.Predict(grpc_request(body), timeout=30)
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert stub.Predict(grpc_request(small_body()), timeout=30).seed == 7


def test_requests_are_counted_by_status_code(server: RunningServer, stub: pb_grpc.PredictorStub) -> None:
    stub.Predict(grpc_request(small_body()), timeout=30)
    with pytest.raises(grpc.RpcError):
        stub.Predict(grpc_request(small_body(dt=1.0)), timeout=30)
    text = httpx.get(f"{server.http_url}/metrics").text
    assert 'nhuman_requests_total{code="OK",transport="grpc"}' in text
    assert 'nhuman_requests_total{code="INVALID_ARGUMENT",transport="grpc"}' in text


def test_a_large_answer_comes_back_whole(stub: pb_grpc.PredictorStub) -> None:
    body = scene_body(agents=10, plans=2, horizon=12, num_samples=500)  # 240,000 values: converted in a thread
    response = stub.Predict(grpc_request(body), timeout=60)
    assert len(response.predictions) == 20
    assert samples(response.predictions[-1]).shape == (500, 12, 2)


@pytest.mark.parametrize("shape", [(20, 12, 2), (1, 1, 2), (0, 12, 2), (3, 100, 2)])
def test_packed_samples_set_what_the_float_list_sets(shape) -> None:
    """`packed_samples` writes the samples field's wire bytes from the array (little-endian
    float32): merged into a message, exactly the floats `samples=list` would set."""
    rng = np.random.default_rng(0)
    samples = (rng.standard_normal(shape) * 50).astype(np.float32)
    if samples.size:
        samples.flat[0] = -0.0  # the sign of zero survives too
    via_list = pb.AgentPrediction(agent_id="a", samples=samples.ravel().tolist(), latent=[1, 2])
    via_bytes = pb.AgentPrediction(agent_id="a", latent=[1, 2])
    via_bytes.MergeFromString(packed_samples(samples))
    assert via_bytes == via_list
    assert via_bytes.SerializeToString() == via_list.SerializeToString()
    np.testing.assert_array_equal(np.asarray(via_bytes.samples, dtype=np.float32).reshape(shape), samples)
    wide = samples.astype(np.float64)  # a float64 array is rounded to float32 as the list path does
    from_wide = pb.AgentPrediction(agent_id="a", latent=[1, 2])
    from_wide.MergeFromString(packed_samples(wide))
    assert from_wide == via_list
