"""Fuzzing at scale: thousands of cases against the HTTP API and the gRPC request decoding.

1. schemathesis (its CLI) against the ``/openapi.json`` of a real server on 127.0.0.1
   (random weights, small limits so every accepted case is cheap): every operation,
   phases examples + coverage + fuzzing, every check (``positive_data_acceptance`` replaced
   by the custom check of `tests.fuzz_hooks`), ``--examples`` per operation and phase;
2. hypothesis over gRPC ``PredictRequest`` bytes (random messages, mutated valid ones, raw
   bytes) through the server's decoding, conversion and validation in process, the model
   run for every accepted request: only answers or InvalidInput;
3. the same bytes through a real grpc.aio server: only OK or INVALID_ARGUMENT.

    .venv/bin/python benchmarks/fuzz.py [--examples 3000] [--grpc-cases 5000] [--seed 1]

Prints the counts and writes benchmarks/results/fuzz.md and fuzz.json; exits 1 on any failure.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import traceback
from pathlib import Path

import grpc
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import machine  # noqa: E402  (benchmarks/, the script's folder)
from hypothesis import strategies as st  # noqa: E402

from service.gen.nhuman.v1 import predictor_pb2 as pb  # noqa: E402
from service.predictor import Predictor  # noqa: E402
from service.testing import export_test_model, running_server  # noqa: E402
from tests.fuzzing import (  # noqa: E402
    decode_and_check,
    encoded_requests,
    fuzz_settings,
    mutated_requests,
    predict_requests,
    run_property,
    run_schemathesis,
)

RESULTS = machine.results_dir()


def grpc_server_check(channel: grpc.Channel):
    call = channel.unary_unary("/nhuman.v1.Predictor/Predict")

    def check(data: bytes) -> str:
        try:
            raw = call(data, timeout=30)
        except grpc.RpcError as error:
            assert error.code() == grpc.StatusCode.INVALID_ARGUMENT, (error.code(), error.details(), data)
            return "INVALID_ARGUMENT"
        response = pb.PredictResponse.FromString(raw)
        for p in response.predictions:
            assert len(p.samples) == p.num_samples * p.horizon * 2, "samples of the wrong size"
            assert np.isfinite(np.asarray(p.samples)).all(), "non-finite samples"
        return "OK"

    return check


def timed(name: str, results: dict, fn) -> None:
    started = time.monotonic()
    try:
        results[name] = {**fn(), "failure": None}
    except Exception as exc:  # a failing property: hypothesis has shrunk it; keep it and go on
        results[name] = {"failure": "".join(traceback.format_exception_only(exc)).strip()[:2000]}
    results[name]["seconds"] = round(time.monotonic() - started, 1)
    print(f"{name}: {json.dumps(results[name])}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=3000, help="schemathesis examples per operation and phase")
    parser.add_argument("--grpc-cases", type=int, default=5000, help="hypothesis cases per gRPC strategy, in process")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    load_before = os.getloadavg()
    results: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        artifact = export_test_model(Path(tmp) / "test.pt")
        with running_server(fuzz_settings(artifact)) as srv:

            def http() -> dict:
                run = run_schemathesis(
                    srv.http_url, max_examples=args.examples, seed=args.seed, workdir=Path(tmp), timeout=3000
                )
                if not run.report:
                    raise RuntimeError(f"schemathesis wrote no report (exit {run.returncode}):\n{run.output[-3000:]}")
                if run.returncode != 0:
                    print(run.output[-6000:])
                return {
                    "cases": run.generated,
                    "failures": run.failures,
                    "exit_code": run.returncode,
                    "per_operation": run.per_operation(),
                }

            timed("schemathesis", results, http)
            assert srv.predictor.ready

            predictor = Predictor(fuzz_settings(artifact, warmup=False))
            predictor.load()
            strategies = {
                "random_messages": predict_requests().map(lambda r: r.SerializeToString()),
                "mutated_bytes": mutated_requests(),
                "raw_bytes": st.binary(max_size=256),
            }
            for name, strategy in strategies.items():

                def in_process(strategy=strategy) -> dict:
                    check = lambda data: decode_and_check(data, predictor)  # noqa: E731
                    run = run_property(strategy, check, max_examples=args.grpc_cases, seed=args.seed)
                    return {"cases": run.cases, "outcomes": dict(run.outcomes)}

                timed(f"grpc_decoding_{name}", results, in_process)

            with grpc.insecure_channel(srv.grpc_target) as channel:

                def through_server() -> dict:
                    check = grpc_server_check(channel)
                    run = run_property(encoded_requests, check, max_examples=args.grpc_cases // 5, seed=args.seed)
                    return {"cases": run.cases, "outcomes": dict(run.outcomes)}

                timed("grpc_server", results, through_server)
    load_after = os.getloadavg()
    failed = [name for name, r in results.items() if r.get("failure") or r.get("failures")]
    summary = {
        "machine": machine.line(),
        "load_average_1m_before_after": [round(load_before[0], 2), round(load_after[0], 2)],
        "arguments": vars(args),
        "results": results,
        "failed": failed,
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "fuzz.json").write_text(json.dumps(summary, indent=1) + "\n")
    lines = [
        "# Fuzzing (`benchmarks/fuzz.py`)",
        "",
        f"Machine: {summary['machine']}; 1-minute load average before / after: {load_before[0]:.2f} / "
        f"{load_after[0]:.2f} (2 cores shared with other work). Arguments: `--examples {args.examples} "
        f"--grpc-cases {args.grpc_cases} --seed {args.seed}`.",
        "",
        "| what | cases | outcomes | failures | seconds |",
        "|---|---:|---|---:|---:|",
    ]
    for name, r in results.items():
        outcomes = r.get("outcomes") or r.get("per_operation") or {}
        failures = r.get("failures", 0) if not r.get("failure") else f"1: {r['failure'][:200]}"
        lines.append(f"| {name} | {r.get('cases', '-')} | {json.dumps(outcomes)} | {failures} | {r['seconds']} |")
    lines += [
        "",
        "schemathesis: cases = all it sent (schema-valid and schema-invalid); per operation, `accepted` / "
        "`rejected` count the schema-valid cases answered 2xx / refused (a 422 allowed only for the rules JSON "
        "Schema cannot state). Its checks: no 5xx, status codes and content types documented, response bodies "
        "and headers conform, schema-invalid bodies refused, schema-valid bodies accepted (custom check), "
        "unsupported methods get 405. gRPC: `invalid` = InvalidInput (INVALID_ARGUMENT), `answered` = the "
        "model ran and every sample was finite and of the right shape.",
        "",
        f"Failed: {', '.join(failed) if failed else 'none'}.",
        "",
    ]
    (RESULTS / "fuzz.md").write_text("\n".join(lines))
    print("\n".join(lines))
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
