"""The clients and `nhuman predict` against a real server on 127.0.0.1 (port 0), random-weight model."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np
import pytest

from clients import (
    AsyncClient,
    AsyncGrpcClient,
    Client,
    GrpcClient,
    InvalidRequest,
    Retry,
    Snapshot,
    StreamReply,
    Unavailable,
)
from clients.cli import main as cli_main
from service.testing import RunningServer, scene_body

ROOT = Path(__file__).resolve().parent.parent


def small(**changes: object) -> Snapshot:
    return Snapshot.from_json(scene_body(agents=3, plans=2, horizon=4, num_samples=5)).replace(**changes)


def test_http_client_returns_typed_predictions_for_every_agent_and_plan(server: RunningServer) -> None:
    with Client(server.http_url) as client:
        prediction = client.predict(small())
    assert [(p.agent_id, p.plan_index) for p in prediction.predictions] == [
        (f"p{i}", k) for i in range(3) for k in range(2)
    ]
    assert all(p.samples.shape == (5, 4, 2) and p.latent.shape == (5,) for p in prediction.predictions)
    assert prediction.samples(1).shape == (3, 5, 4, 2)
    assert prediction.model.name == "test" and prediction.seed == 7


def test_http_and_grpc_clients_give_the_same_futures_for_the_same_seed(server: RunningServer) -> None:
    with Client(server.http_url) as http, GrpcClient(server.grpc_target) as grpc_client:
        a, b = http.predict(small()), grpc_client.predict(small())
    np.testing.assert_allclose(a.samples(0), b.samples(0), atol=1e-5)  # gRPC carries float32
    assert [p.latent.tolist() for p in a.predictions] == [p.latent.tolist() for p in b.predictions]
    assert a.edges == b.edges


def test_model_info_is_the_same_over_http_and_grpc(server: RunningServer) -> None:
    with Client(server.http_url) as http, GrpcClient(server.grpc_target) as grpc_client:
        assert http.model() == grpc_client.model()
        assert http.model().decoder in ("native", "torchscript")
        assert http.ready() and http.healthy()


def test_a_bad_snapshot_raises_invalid_request_naming_the_field_on_both_transports(server: RunningServer) -> None:
    bad = small(dt=0.3)
    with Client(server.http_url) as http, pytest.raises(InvalidRequest) as over_http:
        http.predict(bad)
    with GrpcClient(server.grpc_target) as grpc_client, pytest.raises(InvalidRequest) as over_grpc:
        grpc_client.predict(bad)
    assert over_http.value.field == over_grpc.value.field == "dt"
    assert over_http.value.message == over_grpc.value.message


def test_grpc_stream_answers_every_snapshot_in_order_and_survives_a_bad_one(server: RunningServer) -> None:
    items = [small(seed=1), ("bad", small(dt=0.3)), ("third", small(seed=3))]
    with GrpcClient(server.grpc_target) as client:
        replies = list(client.stream(iter(items)))
    assert [r.request_id for r in replies] == ["0", "bad", "third"]
    assert [r.ok for r in replies] == [True, False, True]
    assert isinstance(replies[1].error, InvalidRequest)
    with pytest.raises(InvalidRequest):
        replies[1].result()
    assert replies[2].result().seed == 3 and replies[2].result().request_id == "third"


def test_async_clients_predict_and_stream_from_an_async_iterator(server: RunningServer) -> None:
    async def ticks() -> AsyncIterator[Snapshot]:
        for seed in range(3):
            await asyncio.sleep(0)
            yield small(seed=seed)

    async def run() -> tuple[int, list[StreamReply]]:
        async with AsyncClient(server.http_url) as http:
            seed = (await http.predict(small(seed=11))).seed
        async with AsyncGrpcClient(server.grpc_target) as grpc_client:
            assert (await grpc_client.model()).name == "test"
            replies = [reply async for reply in grpc_client.stream(ticks())]
        return seed, replies

    seed, replies = asyncio.run(run())
    assert seed == 11
    assert [r.result().seed for r in replies] == [0, 1, 2]


def test_a_closed_port_is_unavailable_after_the_retries() -> None:
    fast = Retry(attempts=2, backoff=0.0, jitter=0.0)
    with Client("http://127.0.0.1:9", retry=fast, timeout=2) as http, pytest.raises(Unavailable):
        http.predict(small())
    with GrpcClient("127.0.0.1:9", retry=fast, timeout=2) as grpc_client, pytest.raises(Unavailable):
        grpc_client.predict(small())


def test_cli_prints_a_summary_over_http_and_grpc(server: RunningServer, capsys: pytest.CaptureFixture[str]) -> None:
    scene = str(ROOT / "examples" / "pedestrians.json")
    assert cli_main(["predict", scene, "--url", server.http_url, "--samples", "4"]) == 0
    over_http = capsys.readouterr().out
    assert cli_main(["predict", scene, "--grpc", "--target", server.grpc_target, "--samples", "4"]) == 0
    over_grpc = capsys.readouterr().out
    for out in (over_http, over_grpc):
        assert "model test 0" in out and "under plan 0 of robot" in out and "plan 2: closest sampled approach" in out
    assert over_http.splitlines()[5:] == over_grpc.splitlines()[5:]  # same table (timings aside)


def test_cli_draws_the_scene_and_its_futures_to_a_png(server: RunningServer, tmp_path: Path) -> None:
    out = tmp_path / "scene.png"
    scene = str(ROOT / "examples" / "pedestrians.json")
    assert cli_main(["predict", scene, "--url", server.http_url, "--samples", "3", "--plot", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000


def test_cli_reports_a_rejected_scene_and_exits_1(
    server: RunningServer, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scene = tmp_path / "bad.json"
    scene.write_text(json.dumps(scene_body(agents=2, plans=0) | {"dt": 0.2}))
    assert cli_main(["predict", str(scene), "--url", server.http_url]) == 1
    assert "dt: must equal the model's dt" in capsys.readouterr().err
