"""Who may call: API keys (HTTP bearer, gRPC metadata) and TLS, with certificates made at test time."""

from __future__ import annotations

import hmac
import logging
import ssl
from collections.abc import Iterator
from pathlib import Path

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from pydantic import ValidationError

from clients import Client, GrpcClient, ServerError, Snapshot
from clients.cli import main as cli_main
from service import auth
from service.auth import ApiKeys, ConfigError, api_keys
from service.gen.nhuman.v1 import predictor_pb2 as pb
from service.gen.nhuman.v1 import predictor_pb2_grpc as pb_grpc
from service.server import Server
from service.settings import Settings
from service.testing import (
    RunningServer,
    grpc_request,
    make_test_certificate,
    running_server,
    scene_body,
)

ENV_KEY = "env-key-0123456789abcdef"
FILE_KEY = "file-key-fedcba9876543210"


@pytest.fixture(scope="module")
def keys_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("keys") / "keys"
    path.write_text(f"# robots of hall 3\n\n{FILE_KEY}\n   # rotated 2026-01-01\nsecond-file-key\n")
    return path


def settings(artifact: Path, **changes: object) -> Settings:
    values: dict = {"host": "127.0.0.1", "http_port": 0, "grpc_port": 0, "model": artifact, "warmup": False}
    return Settings(**{**values, **changes})


def body(seed: int = 7) -> dict:
    return scene_body(agents=2, plans=1, horizon=3, num_samples=2, seed=seed)


# The keys themselves --------------------------------------------------------------------


def test_keys_come_from_the_variable_and_the_file_together(artifact: Path, keys_file: Path) -> None:
    keys = api_keys(settings(artifact, api_keys=f" {ENV_KEY}, other\nthird ", api_keys_file=keys_file))
    assert keys is not None and len(keys) == 5
    for key in (ENV_KEY, "other", "third", FILE_KEY, "second-file-key"):
        assert keys.check(f"Bearer {key}") is None
    assert keys.check(f"bearer   {ENV_KEY} ") is None  # the scheme is case-insensitive
    assert api_keys(settings(artifact)) is None  # no keys: no authentication


@pytest.mark.parametrize(
    ("header", "why"),
    [
        (None, auth.MISSING),
        ("", auth.MISSING),
        (f"Basic {ENV_KEY}", auth.MISSING),
        (ENV_KEY, auth.MISSING),
        ("Bearer", auth.MISSING),
        ("Bearer wrong", auth.INVALID),
        (f"Bearer {ENV_KEY}x", auth.INVALID),
        (f"Bearer {ENV_KEY[:-1]}", auth.INVALID),
        (f"Bearer {ENV_KEY} extra", auth.MISSING),
    ],
    ids=["none", "empty", "basic", "no_scheme", "no_key", "wrong", "longer", "shorter", "extra_word"],
)
def test_anything_but_a_bearer_header_with_a_configured_key_is_refused(header: str | None, why: str) -> None:
    assert ApiKeys([ENV_KEY, FILE_KEY]).check(header) == why


def test_a_key_is_compared_with_every_configured_key_in_constant_time(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[int, int]] = []
    real = hmac.compare_digest

    def counting(a: bytes, b: bytes) -> bool:
        calls.append((len(a), len(b)))
        return real(a, b)

    monkeypatch.setattr(auth.hmac, "compare_digest", counting)
    keys = ApiKeys(["k-one", "k-two-longer", "k3"])
    for presented in ("k-one", "k3", "nope", "a-much-longer-key-than-any-configured-one"):
        calls.clear()
        keys.matches(presented)
        assert calls == [(32, 32)] * 3, presented  # all keys, always; equal-length digests


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("# only a comment\n\n", "holds no key"),
        ("good-key\nbad key with spaces\n", "line 2: a key is printable ASCII without spaces"),
    ],
    ids=["no_key", "key_with_spaces"],
)
def test_a_bad_keys_file_stops_the_server_naming_the_line_never_the_key(
    artifact: Path, tmp_path: Path, text: str, message: str
) -> None:
    path = tmp_path / "keys"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as err:
        Server(settings(artifact, api_keys_file=path))
    assert "good-key" not in str(err.value) and "spaces\n" not in str(err.value)
    with pytest.raises(ConfigError, match="cannot be read"):
        Server(settings(artifact, api_keys_file=tmp_path / "missing"))


def test_settings_never_show_the_keys(artifact: Path) -> None:
    s = settings(artifact, api_keys=ENV_KEY)
    assert ENV_KEY not in repr(s) and ENV_KEY not in str(s.model_dump())


# A server with keys ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def keyed(artifact: Path, keys_file: Path) -> Iterator[RunningServer]:
    with running_server(settings(artifact, api_keys=ENV_KEY, api_keys_file=keys_file)) as srv:
        yield srv


def test_http_predict_and_model_need_a_bearer_key_and_401_says_how(keyed: RunningServer) -> None:
    with httpx.Client(base_url=keyed.http_url, timeout=30) as client:
        for path, method in (("/predict", "POST"), ("/model", "GET")):
            kwargs = {"json": body()} if method == "POST" else {}
            missing = client.request(method, path, **kwargs)
            assert missing.status_code == 401, missing.text
            assert missing.headers["www-authenticate"] == 'Bearer realm="nhuman"'
            assert missing.json() == {
                "code": "unauthenticated",
                "message": auth.MISSING,
                "status": "UNAUTHENTICATED",
                "kind": "unauthenticated",
                "field": None,
                "reason": auth.MISSING,
            }
            wrong = client.request(method, path, headers={"Authorization": "Bearer nope"}, **kwargs)
            assert wrong.status_code == 401 and 'error="invalid_token"' in wrong.headers["www-authenticate"]
            for key in (ENV_KEY, FILE_KEY):
                ok = client.request(method, path, headers={"Authorization": f"Bearer {key}"}, **kwargs)
                assert ok.status_code == 200, ok.text
        for open_path in ("/healthz", "/readyz", "/metrics", "/docs", "/openapi.json"):
            assert client.get(open_path).status_code == 200, open_path
        schema = client.get("/openapi.json").json()
        assert schema["components"]["securitySchemes"] == {"bearer": {"type": "http", "scheme": "bearer"}}
        assert schema["paths"]["/predict"]["post"]["security"] == [{"bearer": []}]
        assert "401" in schema["paths"]["/predict"]["post"]["responses"]
        assert 'nhuman_requests_total{code="401",transport="http"}' in client.get("/metrics").text


def test_a_refused_client_never_gets_its_body_read_and_the_connection_stays_usable(keyed: RunningServer) -> None:
    big = scene_body(agents=50, plans=4, horizon=12, num_samples=2)
    with httpx.Client(base_url=keyed.http_url, timeout=30) as client:
        assert client.post("/predict", json=big).status_code == 401
        ok = client.post("/predict", json=body(), headers={"Authorization": f"Bearer {ENV_KEY}"})
        assert ok.status_code == 200


def test_grpc_predictor_calls_need_the_key_in_metadata_health_and_reflection_do_not(keyed: RunningServer) -> None:
    good = (("authorization", f"Bearer {FILE_KEY}"),)
    with grpc.insecure_channel(keyed.grpc_target) as channel:
        stub = pb_grpc.PredictorStub(channel)
        for metadata in (None, (("authorization", "Bearer nope"),), (("authorization", FILE_KEY),)):
            with pytest.raises(grpc.RpcError) as err:
                stub.Predict(grpc_request(body()), timeout=10, metadata=metadata)
            assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
            with pytest.raises(grpc.RpcError) as err:
                stub.GetModel(pb.GetModelRequest(), timeout=10, metadata=metadata)
            assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
            tick = pb.StreamPredictRequest(request_id="a", request=grpc_request(body()))
            with pytest.raises(grpc.RpcError) as err:
                list(stub.StreamPredict(iter([tick]), timeout=10, metadata=metadata))
            assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert stub.Predict(grpc_request(body()), timeout=10, metadata=good).seed == 7
        assert stub.GetModel(pb.GetModelRequest(), timeout=10, metadata=good).horizon == 12
        tick = pb.StreamPredictRequest(request_id="a", request=grpc_request(body()))
        (reply,) = stub.StreamPredict(iter([tick]), timeout=10, metadata=good)
        assert reply.prediction.seed == 7
        check = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=10)
        assert check.status == health_pb2.HealthCheckResponse.SERVING
    assert (
        'nhuman_requests_total{code="UNAUTHENTICATED",transport="grpc"}' in httpx.get(f"{keyed.http_url}/metrics").text
    )


def test_the_python_clients_send_their_api_key(keyed: RunningServer) -> None:
    snapshot = Snapshot.from_json(body())
    with Client(keyed.http_url, api_key=ENV_KEY) as client:
        assert client.predict(snapshot).seed == 7 and client.model().horizon == 12
    with Client(keyed.http_url) as client, pytest.raises(ServerError) as err:
        client.predict(snapshot)
    assert err.value.status == 401 and err.value.code == "unauthenticated"
    with GrpcClient(keyed.grpc_target, api_key=FILE_KEY) as client:
        assert client.predict(snapshot).seed == 7 and client.model().horizon == 12
        assert [r.result().seed for r in client.stream([snapshot, snapshot])] == [7, 7]
    with GrpcClient(keyed.grpc_target) as client, pytest.raises(ServerError) as err:
        client.predict(snapshot)
    assert err.value.status == "UNAUTHENTICATED"


def test_nhuman_predict_takes_the_key_from_a_flag_or_the_environment(
    keyed: RunningServer, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps(body()))
    http, grpc_ = ["--url", keyed.http_url], ["--grpc", "--target", keyed.grpc_target]
    monkeypatch.delenv("NHUMAN_API_KEY", raising=False)
    assert cli_main(["predict", str(scene), *http]) == 1
    assert "missing API key" in capsys.readouterr().err
    assert cli_main(["predict", str(scene), *http, "--api-key", ENV_KEY]) == 0
    assert cli_main(["predict", str(scene), *grpc_, "--api-key", FILE_KEY]) == 0
    monkeypatch.setenv("NHUMAN_API_KEY", FILE_KEY)
    assert cli_main(["predict", str(scene), *http]) == 0
    assert cli_main(["predict", str(scene), *grpc_]) == 0
    assert "seed 7" in capsys.readouterr().out


def test_keys_never_reach_the_log(artifact: Path, keys_file: Path, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    with running_server(settings(artifact, api_keys=ENV_KEY, api_keys_file=keys_file)) as srv:
        httpx.post(f"{srv.http_url}/predict", json=body(), headers={"Authorization": f"Bearer {ENV_KEY}"})
        httpx.post(f"{srv.http_url}/predict", json=body(), headers={"Authorization": f"Bearer {ENV_KEY}-wrong"})
        with grpc.insecure_channel(srv.grpc_target) as channel, pytest.raises(grpc.RpcError):
            metadata = (("authorization", f"Bearer {FILE_KEY}-wrong"),)
            pb_grpc.PredictorStub(channel).Predict(grpc_request(body()), timeout=10, metadata=metadata)
        metrics = httpx.get(f"{srv.http_url}/metrics").text
    assert caplog.records  # the server did log
    for key in (ENV_KEY, FILE_KEY, "second-file-key"):
        assert key not in caplog.text and key not in metrics


# TLS ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def certificate(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return make_test_certificate(tmp_path_factory.mktemp("tls"))


@pytest.fixture(scope="module")
def tls(artifact: Path, certificate: tuple[Path, Path]) -> Iterator[RunningServer]:
    cert, key = certificate
    with running_server(settings(artifact, tls_cert_file=cert, tls_key_file=key, api_keys=ENV_KEY)) as srv:
        yield srv


def test_a_tls_server_answers_tls_clients_on_both_transports(tls: RunningServer, certificate) -> None:
    cert, _ = certificate
    snapshot = Snapshot.from_json(body())
    assert tls.http_url.startswith("https://")
    with Client(tls.http_url, api_key=ENV_KEY, root_certificates=cert) as client:
        assert client.ready() and client.predict(snapshot).seed == 7
    with GrpcClient(tls.grpc_target, api_key=ENV_KEY, root_certificates=cert) as client:
        assert client.predict(snapshot).seed == 7
        assert [r.result().seed for r in client.stream([snapshot])] == [7]
    with grpc.secure_channel(tls.grpc_target, grpc.ssl_channel_credentials(cert.read_bytes())) as channel:
        check = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=10)
        assert check.status == health_pb2.HealthCheckResponse.SERVING


def test_plain_text_to_a_tls_port_fails_cleanly_and_the_server_keeps_serving(tls: RunningServer, certificate) -> None:
    cert, _ = certificate
    plain_http = tls.http_url.replace("https://", "http://")
    with pytest.raises(httpx.HTTPError):
        httpx.get(f"{plain_http}/healthz", timeout=5)
    with grpc.insecure_channel(tls.grpc_target) as channel, pytest.raises(grpc.RpcError) as err:
        pb_grpc.PredictorStub(channel).Predict(grpc_request(body()), timeout=5)
    assert err.value.code() == grpc.StatusCode.UNAVAILABLE
    with pytest.raises(httpx.ConnectError, match="CERTIFICATE_VERIFY_FAILED"):
        httpx.get(f"{tls.http_url}/healthz", timeout=5)  # a client that does not trust the certificate
    trusting = ssl.create_default_context(cafile=str(cert))
    assert httpx.get(f"{tls.http_url}/readyz", verify=trusting, timeout=5).status_code == 200


def test_nhuman_predict_over_tls(tls: RunningServer, certificate, tmp_path: Path) -> None:
    import json

    cert, _ = certificate
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps(body()))
    common = ["--api-key", ENV_KEY, "--cacert", str(cert)]
    assert cli_main(["predict", str(scene), "--url", tls.http_url, *common]) == 0
    assert cli_main(["predict", str(scene), "--grpc", "--target", tls.grpc_target, *common]) == 0


def test_tls_needs_a_certificate_and_its_key(artifact: Path, certificate, tmp_path: Path) -> None:
    cert, _ = certificate
    with pytest.raises(ValidationError, match="set both"):
        settings(artifact, tls_cert_file=cert)
    garbage = tmp_path / "garbage.pem"
    garbage.write_text("not a key")
    with pytest.raises(ConfigError, match="not a PEM certificate and its key"):
        Server(settings(artifact, tls_cert_file=cert, tls_key_file=garbage))
    with pytest.raises(ConfigError, match="cannot be read"):
        Server(settings(artifact, tls_cert_file=cert, tls_key_file=tmp_path / "missing.pem"))
