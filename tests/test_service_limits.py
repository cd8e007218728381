"""Each size and concurrency limit, exceeded: a clean error, and the server keeps serving.
And request data is never unpickled or evaluated (an AST scan of service/ and clients/)."""

from __future__ import annotations

import ast
import queue
import socket
from collections.abc import Iterator
from pathlib import Path

import grpc
import httpx
import pytest

from service.gen.nhuman.v1 import predictor_pb2 as pb
from service.gen.nhuman.v1 import predictor_pb2_grpc as pb_grpc
from service.settings import Settings
from service.testing import RunningServer, export_test_model, grpc_request, running_server, scene_body, wait_until

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningServer]:
    artifact = export_test_model(tmp_path_factory.mktemp("model") / "test.pt")
    settings = Settings(
        host="127.0.0.1",
        http_port=0,
        grpc_port=0,
        model=artifact,
        warmup=False,
        max_body_bytes=64_000,
        grpc_max_send_bytes=200_000,
        grpc_max_concurrent_rpcs=4,
        grpc_max_streams=2,
    )
    with running_server(settings) as srv:
        yield srv


def small(seed: int = 7) -> dict:
    return scene_body(agents=2, plans=1, horizon=3, num_samples=2, seed=seed)


def big_history() -> dict:
    body = small()
    body["agents"][0]["history"] = [[1.0, 2.0]] * 8000  # ~ 100 kB of JSON, ~ 150 kB of protobuf
    return body


def still_serving(srv: RunningServer) -> None:
    assert httpx.post(f"{srv.http_url}/predict", json=small(), timeout=30).status_code == 200
    with grpc.insecure_channel(srv.grpc_target) as channel:
        assert pb_grpc.PredictorStub(channel).Predict(grpc_request(small()), timeout=30).seed == 7


def test_an_http_body_over_the_limit_is_413_with_or_without_a_content_length(server: RunningServer) -> None:
    import orjson

    data = orjson.dumps(big_history())
    assert len(data) > 64_000
    sized = httpx.post(f"{server.http_url}/predict", content=data, headers={"content-type": "application/json"})
    chunked = httpx.post(f"{server.http_url}/predict", content=iter([data[:30_000], data[30_000:]]))
    with socket.create_connection(("127.0.0.1", server.server.http_port), timeout=10) as sock:
        sock.sendall(b"POST /predict HTTP/1.1\r\nHost: x\r\nContent-Length: 1000000000\r\n\r\n{")
        huge = sock.recv(4096)
    for r in (sized, chunked):
        assert r.status_code == 413 and r.json()["code"] == "payload_too_large", r.text
        assert r.json()["message"] == "body: larger than the limit of 64000 bytes"
    assert huge.startswith(b"HTTP/1.1 413 ")  # refused from the header alone, the body never read
    still_serving(server)


def test_a_grpc_message_over_the_receive_limit_is_resource_exhausted_unary_and_streamed(server: RunningServer) -> None:
    with grpc.insecure_channel(server.grpc_target) as channel:
        stub = pb_grpc.PredictorStub(channel)
        with pytest.raises(grpc.RpcError) as err:
            stub.Predict(grpc_request(big_history()), timeout=30)
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        tick = pb.StreamPredictRequest(request_id="big", request=grpc_request(big_history()))
        with pytest.raises(grpc.RpcError) as err:
            list(stub.StreamPredict(iter([tick]), timeout=30))
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    still_serving(server)


def test_an_answer_over_the_send_limit_fails_that_call_only(server: RunningServer) -> None:
    body = scene_body(agents=10, plans=1, horizon=12, num_samples=400)  # 96,000 floats: ~ 400 kB
    with grpc.insecure_channel(server.grpc_target) as channel:
        with pytest.raises(grpc.RpcError) as err:
            pb_grpc.PredictorStub(channel).Predict(grpc_request(body), timeout=30)
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, err.value
    still_serving(server)


def _open_stream(stub: pb_grpc.PredictorStub) -> tuple[queue.Queue, object]:
    """A stream that has answered once and stays open until None is put on its queue."""
    ticks: queue.Queue = queue.Queue()
    stream = stub.StreamPredict(iter(ticks.get, None), timeout=60)
    ticks.put(pb.StreamPredictRequest(request_id="0", request=grpc_request(small())))
    assert next(stream).prediction.seed == 7
    return ticks, stream


def test_streams_over_grpc_max_streams_are_refused_while_unary_calls_go_on(server: RunningServer) -> None:
    with grpc.insecure_channel(server.grpc_target) as channel:
        stub = pb_grpc.PredictorStub(channel)
        opened = [_open_stream(stub) for _ in range(2)]
        tick = pb.StreamPredictRequest(request_id="x", request=grpc_request(small()))
        with pytest.raises(grpc.RpcError) as err:
            list(stub.StreamPredict(iter([tick]), timeout=30))
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "too many open streams: at most 2" in err.value.details()
        assert stub.Predict(grpc_request(small()), timeout=30).seed == 7  # unary calls still fit
        ticks, stream = opened.pop()
        ticks.put(None)
        assert list(stream) == []
        wait_until(lambda: _try_stream(stub))  # room again once the server has closed it
        for ticks, _ in opened:
            ticks.put(None)


def _try_stream(stub: pb_grpc.PredictorStub) -> bool:
    tick = pb.StreamPredictRequest(request_id="y", request=grpc_request(small()))
    try:
        return [r.prediction.seed for r in stub.StreamPredict(iter([tick]), timeout=30)] == [7]
    except grpc.RpcError as exc:
        if exc.code() != grpc.StatusCode.RESOURCE_EXHAUSTED:
            raise
        return False


def test_calls_over_grpc_max_concurrent_rpcs_are_resource_exhausted(tmp_path: Path) -> None:
    artifact = export_test_model(tmp_path / "test.pt")
    s = Settings(host="127.0.0.1", http_port=0, grpc_port=0, model=artifact, warmup=False, grpc_max_concurrent_rpcs=2)
    with running_server(s) as srv, grpc.insecure_channel(srv.grpc_target) as channel:
        stub = pb_grpc.PredictorStub(channel)
        opened = [_open_stream(stub) for _ in range(2)]  # two calls in progress: the limit
        with pytest.raises(grpc.RpcError) as err:
            stub.Predict(grpc_request(small()), timeout=30)
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        for ticks, stream in opened:
            ticks.put(None)
            assert list(stream) == []
        wait_until(lambda: _try_predict(stub))


def _try_predict(stub: pb_grpc.PredictorStub) -> bool:
    try:
        return stub.Predict(grpc_request(small()), timeout=30).seed == 7
    except grpc.RpcError as exc:
        if exc.code() != grpc.StatusCode.RESOURCE_EXHAUSTED:
            raise
        return False


# Request data is never unpickled or evaluated -----------------------------------------

FORBIDDEN_MODULES = {"pickle", "cPickle", "_pickle", "dill", "cloudpickle", "marshal", "shelve", "jsonpickle"}
FORBIDDEN_CALLS = {"eval", "exec", "compile", "__import__"}
FORBIDDEN_ATTRIBUTES = {
    ("yaml", "load"),  # yaml.safe_load is the one allowed
    ("yaml", "unsafe_load"),
    ("yaml", "full_load"),
    ("torch", "load"),  # unpickles; artifacts load through model.export (TorchScript)
    ("numpy", "load"),
    ("np", "load"),
}


def offences(path: Path) -> list[str]:
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        where = f"{path.relative_to(ROOT)}:{getattr(node, 'lineno', 0)}"
        if isinstance(node, ast.Import):
            found += [f"{where} import {a.name}" for a in node.names if a.name.split(".")[0] in FORBIDDEN_MODULES]
        elif isinstance(node, ast.ImportFrom) and node.module:
            if node.module.split(".")[0] in FORBIDDEN_MODULES:
                found.append(f"{where} from {node.module} import")
            found += [f"{where} from {node.module} import {a.name}" for a in node.names if a.name in FORBIDDEN_CALLS]
        elif isinstance(node, ast.Call):
            func = node.func
            if isinstance(func, ast.Name) and func.id in FORBIDDEN_CALLS:
                found.append(f"{where} {func.id}()")
            if isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name):
                if (func.value.id, func.attr) in FORBIDDEN_ATTRIBUTES:
                    found.append(f"{where} {func.value.id}.{func.attr}()")
                if func.attr in FORBIDDEN_CALLS and func.value.id == "builtins":
                    found.append(f"{where} builtins.{func.attr}()")
    return found


def test_the_scan_finds_what_it_looks_for(tmp_path: Path) -> None:
    bad = ROOT / "tests" / "_scan_sample.py"
    bad.write_text("import pickle\nfrom marshal import loads\nimport yaml\neval('1')\nyaml.load(x)\nexec(y)\n")
    try:
        assert len(offences(bad)) == 5
    finally:
        bad.unlink()


def test_service_and_clients_never_unpickle_or_evaluate_anything() -> None:
    files = sorted((ROOT / "service").rglob("*.py")) + sorted((ROOT / "clients").rglob("*.py"))
    assert len(files) > 20
    assert [o for path in files for o in offences(path)] == []
