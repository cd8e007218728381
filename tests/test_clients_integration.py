"""The clients and `nhuman predict` against a real server on 127.0.0.1 (port 0), random-weight model."""

from __future__ import annotations

import asyncio
import json
import re
from collections.abc import AsyncIterator
from pathlib import Path

import grpc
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
    Superseded,
    Timeout,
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
        assert http.model().most_likely == "expected"
        assert http.ready() and http.healthy()


def test_a_bad_snapshot_raises_invalid_request_naming_the_field_on_both_transports(server: RunningServer) -> None:
    bad = small(dt=0.3)
    with Client(server.http_url) as http, pytest.raises(InvalidRequest) as over_http:
        http.predict(bad)
    with GrpcClient(server.grpc_target) as grpc_client, pytest.raises(InvalidRequest) as over_grpc:
        grpc_client.predict(bad)
    assert over_http.value.field == over_grpc.value.field == "dt"
    assert over_http.value.message == over_grpc.value.message
    for attribute in ("grpc_code", "code", "reason"):
        assert getattr(over_http.value, attribute) == getattr(over_grpc.value, attribute), attribute
    assert over_grpc.value.grpc_code == grpc.StatusCode.INVALID_ARGUMENT and over_grpc.value.reason.startswith("must")


def test_an_expired_deadline_raises_timeout_on_both_transports_and_on_a_stream(server: RunningServer) -> None:
    with Client(server.http_url) as http, pytest.raises(Timeout) as over_http:
        http.predict(small(), deadline_ms=0)
    with GrpcClient(server.grpc_target) as grpc_client:
        with pytest.raises(Timeout) as over_grpc:
            grpc_client.predict(small(deadline_ms=0))
        replies = list(grpc_client.stream([small(seed=1), small(seed=2)], deadline_ms=0))
        assert grpc_client.predict(small(), deadline_ms=60_000).seed == 7
    for error in (over_http.value, over_grpc.value, *(r.error for r in replies)):
        assert (error.grpc_code, error.code) == (grpc.StatusCode.DEADLINE_EXCEEDED, "deadline_exceeded")
    assert over_http.value.status == 504 and over_grpc.value.status == "DEADLINE_EXCEEDED"


def test_a_newest_first_stream_answers_every_snapshot_in_order_predicted_or_superseded(server: RunningServer) -> None:
    items = [(f"t{i}", small(seed=i)) for i in range(20)]
    with GrpcClient(server.grpc_target) as client:
        replies = list(client.stream(iter(items), newest_first=True))
    assert [r.request_id for r in replies] == [rid for rid, _ in items]
    assert all(r.ok or r.superseded for r in replies)
    assert replies[-1].ok and replies[-1].result().seed == 19  # the newest is always predicted
    for n, reply in enumerate(replies):
        if reply.superseded:
            assert isinstance(reply.error, Superseded)
            assert int(reply.error.by_request_id[1:]) > n
        else:
            assert reply.result().seed == n


def test_the_async_client_streams_newest_first_with_a_deadline(server: RunningServer) -> None:
    async def run() -> list[StreamReply]:
        async with AsyncGrpcClient(server.grpc_target) as client:
            items = [small(seed=s) for s in range(5)] + [small(seed=9, dt=0.3)]
            return [r async for r in client.stream(items, newest_first=True, max_in_flight=2, deadline_ms=60_000)]

    replies = asyncio.run(run())
    assert [r.request_id for r in replies] == [str(i) for i in range(6)]
    assert replies[4].ok and all(r.ok or r.superseded for r in replies[:5])
    assert isinstance(replies[5].error, InvalidRequest) and replies[5].error.field == "dt"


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


def test_cli_streams_a_scene_newest_first_and_reports_what_came_back(
    server: RunningServer, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scene = tmp_path / "small.json"
    scene.write_text(json.dumps(scene_body(agents=3, plans=1, horizon=4, num_samples=5)))
    args = ["predict", str(scene), "--target", server.grpc_target, "--stream", "6", "--newest-first"]
    assert cli_main(args) == 0
    out = capsys.readouterr().out
    assert out.startswith("6 snapshots over one stream (newest first, no wait)")
    answered, superseded = map(int, re.search(r"answered (\d+) .*superseded (\d+), errors 0", out).groups())
    assert answered + superseded == 6 and answered >= 1
    assert cli_main(["predict", str(scene), "--url", server.http_url, "--deadline-ms", "0"]) == 1
    assert "deadline exceeded" in capsys.readouterr().err
