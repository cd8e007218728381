"""A bounded smoke version of ``benchmarks/load_bench.py``: mixed HTTP and gRPC-stream load on a
real server, every answer checked; past capacity only deliberate refusals."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import orjson
import pytest

from model.inference import native_bfloat16
from service.http_app import to_query
from service.predictor import Predictor
from service.settings import Settings, default_model_path
from service.testing import RunningServer, running_server
from tests.load import TOLERANCE_M, check, deviation, load_scenes, references, run_load


def settings(artifact: Path, **changes: object) -> Settings:
    # Answers are compared with the unloaded reference to 1e-4 m, which holds for the float32
    # decoder; a bfloat16 one depends on its batch company (the xfail test at the end).
    return Settings(host="127.0.0.1", http_port=0, grpc_port=0, model=artifact, precision="float32", **changes)


@pytest.fixture(scope="module")
def server(artifact: Path) -> Iterator[RunningServer]:
    with running_server(settings(artifact)) as srv:
        yield srv


def _load(srv: RunningServer, clients: int, requests: int):
    scenes = load_scenes()

    async def go():
        refs = await references(srv.http_url, srv.grpc_target, scenes)
        return await run_load(
            srv.http_url, srv.grpc_target, clients=clients, requests=requests, scenes=scenes, refs=refs
        )

    return asyncio.run(go())


@pytest.mark.timeout(120)
def test_200_requests_from_8_clients_over_both_transports_all_get_the_reference_answer(server: RunningServer) -> None:
    result = _load(server, clients=8, requests=200)
    summary = result.summary()
    assert summary["errors"] == summary["mismatches"] == 0, result.errors
    assert summary["ok"] == summary["requests"] >= 200
    assert summary["http"]["ok"] > 50 and summary["grpc"]["ok"] > 50, summary


@pytest.mark.timeout(120)
def test_past_capacity_the_only_refusals_are_deliberate_and_counted(artifact: Path) -> None:
    with running_server(settings(artifact, queue_max=1, batching=False)) as srv:
        result = _load(srv, clients=16, requests=200)
    summary = result.summary()
    assert summary["errors"] == summary["mismatches"] == 0, result.errors
    assert summary["overloaded"] > 0 and summary["ok"] > 0, summary
    assert summary["http"]["overloaded"] + summary["grpc"]["overloaded"] == summary["overloaded"]


def test_the_checker_refuses_a_wrong_answer(server: RunningServer) -> None:
    scenes = load_scenes()[:2]
    refs = asyncio.run(references(server.http_url, server.grpc_target, scenes))
    assert check(refs[0], refs[0]) is None
    assert check(refs[1], refs[0]) is not None  # another scene
    shifted = refs[0].predictions[0].samples + 1e-3
    wrong = type(refs[0])(
        **{
            **refs[0].__dict__,
            "predictions": (
                type(refs[0].predictions[0])(**{**refs[0].predictions[0].__dict__, "samples": shifted}),
                *refs[0].predictions[1:],
            ),
        }
    )
    assert check(wrong, refs[0]).startswith("values:")


def _alone_vs_batched(precision: str) -> float:
    """Largest difference (m) between each load scene answered alone and in one batch with the others."""
    predictor = Predictor(Settings(model=default_model_path(), warmup=False))
    predictor.load()
    predictor.model.set_precision(precision)
    jobs = [predictor.prepare(to_query(orjson.dumps(s.to_json()))) for s in load_scenes()]
    worst = 0.0
    for job in jobs:
        company = [j for j in jobs if j.key == job.key]
        batched = predictor._run(company)[next(i for i, j in enumerate(company) if j is job)]
        (alone,) = predictor._run([job])
        for a, b in zip(alone.predictions, batched.predictions, strict=True):
            assert np.array_equal(a.latent, b.latent)
            worst = max(worst, deviation(a.samples, b.samples))
    return worst


def test_with_the_float32_decoder_a_scene_gets_the_same_answer_alone_or_batched() -> None:
    assert _alone_vs_batched("float32") <= TOLERANCE_M


@pytest.mark.skipif(not native_bfloat16(), reason="bfloat16 is emulated on this CPU (another kernel)")
@pytest.mark.xfail(
    strict=True,
    reason="found by the load test: with the bfloat16 decoder (precision=auto picks it on AMX CPUs) a scene's "
    "samples move by ~2.5 mm with the scenes it is batched with, so the same request and seed get another "
    "answer under load than alone (README: 'a scene gets the same answer alone or batched with others')",
)
def test_with_the_bfloat16_decoder_a_scene_gets_the_same_answer_alone_or_batched() -> None:
    assert _alone_vs_batched("bfloat16") <= TOLERANCE_M
