"""A bounded smoke version of ``benchmarks/load_bench.py``: mixed HTTP and gRPC-stream load on a
real server, every answer checked; past capacity only deliberate refusals."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import orjson
import pytest

from model import native
from service.http_app import to_query
from service.predictor import Predictor
from service.settings import Settings, default_model_path
from service.testing import RunningServer, running_server
from tests.load import TOLERANCE_M, check, deviation, load_scenes, references, run_load


def settings(artifact: Path, **changes: object) -> Settings:
    # Answers are compared with the unloaded reference to 1e-4 m; with the native code they are
    # the same bit for bit in either precision (the tests at the end).
    return Settings(host="127.0.0.1", http_port=0, grpc_port=0, model=artifact, **changes)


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


def _alone_vs_batched(precision: str, decoder: str) -> float:
    """Largest difference (m) between each load scene answered alone and in one batch with the others."""
    predictor = Predictor(Settings(model=default_model_path(), warmup=False, decoder=decoder, precision=precision))
    predictor.load()
    assert (predictor.model.precision, predictor.model.decoder) == (precision, decoder)
    jobs = [predictor.prepare(to_query(orjson.dumps(s.to_json()))) for s in load_scenes()]
    assert max(sum(j.key == job.key for j in jobs) for job in jobs) >= 3  # some really share a call
    worst = 0.0
    for job in jobs:
        company = [j for j in jobs if j.key == job.key]
        batched = predictor._run(company)[next(i for i, j in enumerate(company) if j is job)]
        (alone,) = predictor._run([job])
        for a, b in zip(alone.predictions, batched.predictions, strict=True):
            assert np.array_equal(a.latent, b.latent)
            worst = max(worst, deviation(a.samples, b.samples))
    return worst


@pytest.mark.skipif(not native.available(), reason=f"no native decoder: {native.unavailable_reason()}")
@pytest.mark.parametrize(
    "precision",
    ["float32", pytest.param("bfloat16", marks=pytest.mark.skipif(not native.bfloat16_available(), reason="no BF16"))],
)
def test_with_the_native_code_a_scene_gets_the_same_answer_alone_or_batched_bit_for_bit(precision) -> None:
    """The C++ encoders and decoder work row by row and every MKL product is 16 columns or
    wider, so the company a scene is batched with changes nothing, not even in bfloat16
    (whose rounding magnified the last-bit differences of narrow products to ~2.5 mm)."""
    assert _alone_vs_batched(precision, "native") == 0.0


def test_with_the_torchscript_decoder_a_scene_gets_the_same_answer_alone_or_batched() -> None:
    """The artifact's own code (where no C++ compiler is): the same to float rounding."""
    assert _alone_vs_batched("float32", "torchscript") <= TOLERANCE_M
