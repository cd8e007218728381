"""Fuzzing harnesses shared by the test suite (bounded) and ``benchmarks/fuzz.py`` (thousands of cases).

HTTP: `run_schemathesis` runs schemathesis's own CLI against the ``/openapi.json`` of a
REAL running server (every operation; phases examples, coverage and fuzzing; every check
but ``positive_data_acceptance``, replaced by the stricter-where-it-can custom check of
`tests.fuzz_hooks`) and returns its JSON report.

gRPC: hypothesis strategies for ``PredictRequest`` messages (every field, hostile values
included), mutations of valid encoded requests, and raw random bytes. `decode_and_check`
runs one encoded request through the server's own decoding (`service.grpc_app.lenient`)
and conversion (`service.grpc_app.to_query`, `Predictor.prepare`) and says what came out;
anything but an answer or an `InvalidInput` is a bug. `run_property` runs a check over a
strategy with hypothesis, deterministically, and counts the cases.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import hypothesis
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.errors import InvalidInput
from service.gen.nhuman.v1 import predictor_pb2 as pb
from service.grpc_app import lenient, to_query
from service.predictor import Predictor
from service.settings import Settings
from service.testing import grpc_request, scene_body

ROOT = Path(__file__).resolve().parent.parent

# Small limits keep every accepted fuzz case cheap for the model (and the schema states them).
FUZZ_LIMITS = {
    "max_agents": 8,
    "max_plans": 3,
    "max_samples": 16,
    "default_samples": 4,
    "max_horizon": 16,
    "max_history_points": 32,
    "max_output_points": 2000,
}


def fuzz_settings(model: Path, **changes: Any) -> Settings:
    return Settings(host="127.0.0.1", http_port=0, grpc_port=0, model=model, **{**FUZZ_LIMITS, **changes})


# HTTP: schemathesis against the running service ----------------------------------------


@dataclass
class SchemathesisRun:
    returncode: int
    report: dict[str, Any]
    output: str

    @property
    def generated(self) -> int:
        return int(self.report.get("test_cases", {}).get("generated", 0))

    @property
    def failures(self) -> int:
        return int(self.report.get("test_cases", {}).get("with_failures", 0)) + len(self.report.get("errors", []))

    def per_operation(self) -> dict[str, dict[str, int]]:
        """Operation -> {accepted, rejected} summed over phases (schemathesis's own counts)."""
        out: dict[str, dict[str, int]] = {}
        for operation, phases in self.report.get("valid_rates", {}).items():
            total = Counter()
            for counts in phases.values():
                total.update({k: counts.get(k, 0) for k in ("accepted", "rejected")})
            out[operation] = dict(total)
        return out


def run_schemathesis(
    base_url: str, *, max_examples: int, seed: int | None, workdir: Path, timeout: float
) -> SchemathesisRun:
    """``schemathesis run`` against ``{base_url}/openapi.json``; its caches and report go to ``workdir``.
    ``seed`` None: schemathesis's deterministic mode (the same cases every run)."""
    report = workdir / "schemathesis.json"
    cli = Path(sys.executable).with_name("schemathesis")
    command = [
        str(cli),
        "run",
        f"{base_url}/openapi.json",
        "--phases",
        "examples,coverage,fuzzing",
        "--checks",
        "all",
        "--exclude-checks",
        "positive_data_acceptance,not_a_server_error",
        "--max-examples",
        str(max_examples),
        *(["--generation-deterministic"] if seed is None else ["--seed", str(seed), "--generation-database", "none"]),
        "--continue-on-failure",
        "--workers",
        "1",
        "--request-timeout",
        "30",
        "--no-color",
        "--report",
        "json",
        "--report-json-path",
        str(report),
    ]
    env = {**os.environ, "SCHEMATHESIS_HOOKS": "tests.fuzz_hooks", "PYTHONPATH": str(ROOT)}
    done = subprocess.run(command, cwd=workdir, env=env, capture_output=True, text=True, timeout=timeout)
    loaded = json.loads(report.read_text()) if report.is_file() else {}
    return SchemathesisRun(done.returncode, loaded, done.stdout + done.stderr)


# gRPC: strategies ----------------------------------------------------------------------

UINT32, UINT64 = 2**32 - 1, 2**64 - 1
any_double = st.floats(allow_nan=True, allow_infinity=True)
plausible = st.floats(-20.0, 20.0)
hostile_coordinate = st.one_of(
    st.floats(-1e6, 1e6),
    st.sampled_from([0.0, -0.0, 1e6, -1e6, 1e6 + 1, 5e-324, 1e308]),
    any_double,
)
agent_id = st.one_of(st.sampled_from(["a0", "a1", "robot", ""]), st.text(max_size=8))
node_type = st.one_of(st.sampled_from(["BIKE", "", "pedestrian"]), st.text(max_size=6))
count = st.one_of(st.integers(0, 20), st.integers(0, UINT32))


_HOSTILE = st.sampled_from([False] * 5 + [True])  # shrinks towards False: minimal failures are plausible


@st.composite
def predict_requests(draw: st.DrawFn) -> pb.PredictRequest:
    """A ``PredictRequest`` with every field drawn: each field is plausible, or (one time in
    six) hostile: wrong types, empty or duplicate ids, huge, NaN or infinite numbers,
    unknown enum values, absent fields. Plausible enough that many requests reach the model."""

    def hostile() -> bool:
        return draw(_HOSTILE)

    def points(max_size: int) -> list[pb.Point]:
        coordinate = hostile_coordinate if hostile() else plausible
        size = draw(st.integers(0 if hostile() else 1, max_size))
        return [pb.Point(x=draw(coordinate), y=draw(coordinate)) for _ in range(size)]

    request = pb.PredictRequest()
    for i in range(draw(st.integers(0, 6))):
        request.agents.add(
            id=draw(agent_id) if hostile() else f"a{i}",
            type=draw(node_type) if hostile() else "PEDESTRIAN",
            history=points(12),
        )
    if not hostile():
        request.dt = draw(any_double) if hostile() else 0.4
    horizon = draw(st.integers(1, 16))
    if not hostile():
        request.horizon = draw(count) if hostile() else horizon
    if not hostile():
        request.num_samples = draw(count) if hostile() else draw(st.integers(1, 16))
    if draw(st.booleans()):
        ids = [a.id for a in request.agents] or ["robot"]
        request.conditioning.agent_id = draw(agent_id) if hostile() else draw(st.sampled_from(ids))
        for _ in range(draw(st.integers(0, 4)) if hostile() else draw(st.integers(1, 3))):
            length = draw(st.integers(0, 20)) if hostile() else (request.horizon if request.HasField("horizon") else 12)
            plan = request.conditioning.plans.add()
            coordinate = hostile_coordinate if hostile() else plausible
            plan.points.extend(pb.Point(x=draw(coordinate), y=draw(coordinate)) for _ in range(length))
    if draw(st.booleans()):
        request.seed = draw(st.integers(0, UINT64)) if hostile() else draw(st.integers(0, 1000))
    request.output = draw(st.integers(-(2**31), 2**31 - 1)) if hostile() else draw(st.sampled_from([0, 1, 2]))
    return request


def _valid_encoded(n: int) -> bytes:
    body = scene_body(agents=1 + n % 3, plans=n % 2, horizon=4, num_samples=2, history=1 + n % 8, rng_seed=n)
    return grpc_request(body).SerializeToString()


@st.composite
def mutated_requests(draw: st.DrawFn) -> bytes:
    """A valid encoded request with a few bytes flipped, inserted, deleted, or cut off."""
    data = bytearray(_valid_encoded(draw(st.integers(0, 11))))
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["flip", "insert", "delete", "truncate"]))
        at = draw(st.integers(0, max(0, len(data) - 1)))
        if kind == "flip" and data:
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif kind == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=4))
        elif kind == "delete" and data:
            del data[at]
        elif kind == "truncate":
            del data[at:]
    return bytes(data)


encoded_requests = st.one_of(
    predict_requests().map(lambda r: r.SerializeToString()),
    mutated_requests(),
    st.binary(max_size=256),
)


# gRPC: the property --------------------------------------------------------------------


def decode_and_check(data: bytes, predictor: Predictor, *, run_model: bool = True) -> str:
    """Run ``data`` through the server's decoding, conversion and validation (and the model
    when accepted): "invalid" or "answered"; raises AssertionError on anything else."""
    message = lenient(pb.PredictRequest)(data)
    try:
        job = predictor.prepare(to_query(message))
    except InvalidInput as error:
        assert error.field and error.reason and error.message == f"{error.field}: {error.reason}", error
        return "invalid"
    if run_model:
        (scene,) = predictor._run([job])
        for p in scene.predictions:
            assert p.samples.shape[1:] == (job.horizon, 2), p.samples.shape
            assert np.isfinite(p.samples).all(), f"non-finite samples for {message}"
    return "answered"


@dataclass
class PropertyRun:
    cases: int = 0
    outcomes: Counter = field(default_factory=Counter)


def run_property(
    strategy: st.SearchStrategy, check: Callable[[Any], str], *, max_examples: int, seed: int | None = None
) -> PropertyRun:
    """``check`` over ``max_examples`` draws of ``strategy``, counting its outcomes; the same
    draws every run (hypothesis's derandomized mode, or ``seed``). A failing check raises
    (hypothesis shrinks it to a minimal case first)."""
    run = PropertyRun()

    @settings(
        max_examples=max_examples,
        derandomize=seed is None,
        database=None,
        deadline=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(strategy)
    def prop(value: Any) -> None:
        outcome = check(value)
        run.cases += 1
        run.outcomes[outcome] += 1

    if seed is not None:
        prop = hypothesis.seed(seed)(prop)
    prop()
    return run


def finite(values: Any) -> bool:
    return all(math.isfinite(v) for v in values)
