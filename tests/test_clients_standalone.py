"""The client distribution installs alone (`pip install ./clients`: no torch, no service) and works.

Builds a fresh virtual environment with nothing but that distribution and its dependencies
(from the package index or pip's cache), checks that torch, the model and the service are
not importable there, and runs the HTTP and gRPC clients from it against a real server on
127.0.0.1 (this process's, random-weight model).
"""

from __future__ import annotations

import json
import os
import subprocess
import venv
from pathlib import Path

import pytest

from service.testing import scene_body

ROOT = Path(__file__).resolve().parent.parent

CLIENT_SCRIPT = """
import importlib.util, json, sys
import numpy as np
missing = [m for m in ("torch", "model", "service", "training") if importlib.util.find_spec(m) is not None]
from clients import Client, GrpcClient, Snapshot
import clients
snapshot = Snapshot.from_json(json.loads(sys.argv[3]))
with Client(sys.argv[1]) as client:
    http = client.predict(snapshot)
with GrpcClient(sys.argv[2]) as client:
    grpc = [reply.result() for reply in client.stream([snapshot, snapshot])]
print(json.dumps({
    "importable": missing,
    "clients_from": clients.__file__,
    "http_shape": list(http.predictions[0].samples.shape),
    "grpc_answers": len(grpc),
    "same": bool(np.allclose(grpc[0].predictions[0].samples, http.predictions[0].samples, atol=1e-4)),
}))
"""


@pytest.fixture(scope="module")
def client_venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("client-venv")
    venv.create(folder, with_pip=True, system_site_packages=False, clear=True)
    python = folder / "bin" / "python"
    # A copy of the folder, so that the build leaves nothing in the checkout.
    source = folder / "src"
    subprocess.run(["cp", "-r", str(ROOT / "clients"), str(source)], check=True)
    subprocess.run(
        [str(python), "-m", "pip", "install", "--quiet", "--disable-pip-version-check", str(source)],
        check=True,
        timeout=240,
        env={**os.environ, "PIP_NO_INPUT": "1"},
    )
    return python


def test_the_client_alone_installs_without_torch_and_talks_to_a_real_server(client_venv, server, tmp_path):
    body = scene_body(agents=3, plans=2, horizon=4, num_samples=5)
    body["seed"] = 3
    run = subprocess.run(
        [str(client_venv), "-c", CLIENT_SCRIPT, server.http_url, server.grpc_target, json.dumps(body)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,  # not the checkout, whose folders would be importable from the working directory
    )
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["importable"] == [], f"importable in the client-only environment: {out['importable']}"
    assert str(client_venv.parent.parent) in out["clients_from"]
    assert out["http_shape"] == [5, 4, 2]
    assert out["grpc_answers"] == 2 and out["same"]


def test_the_client_distribution_declares_no_torch_and_no_service():
    import tomllib

    project = tomllib.loads((ROOT / "clients" / "pyproject.toml").read_text())["project"]
    names = {d.split(">")[0].split("=")[0].split("<")[0].strip().lower() for d in project["dependencies"]}
    assert names == {"httpx", "grpcio", "grpcio-status", "googleapis-common-protos", "protobuf", "numpy"}
