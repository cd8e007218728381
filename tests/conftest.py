"""Fixtures shared by the test modules."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from service.settings import Settings
from service.testing import RunningServer, export_test_model, running_server


@pytest.fixture(scope="session")
def artifact(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small artifact with random weights (wire and service tests need no trained model).
    Shared by every test: tests that damage a model file damage a copy."""
    return export_test_model(tmp_path_factory.mktemp("model") / "test.pt")


@pytest.fixture
def emulated_bfloat16(monkeypatch: pytest.MonkeyPatch) -> None:
    """Let bfloat16 run where the CPU would emulate it (the service refuses it there): for
    tests of bfloat16's numbers, not its speed."""
    import model.inference

    monkeypatch.setattr(model.inference, "cpu_has_bfloat16", lambda: True)


@pytest.fixture
def one_thread() -> Iterator[None]:
    """The machine is shared: one intra-op thread, as training uses by default."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningServer]:
    """A real server on 127.0.0.1 (ports 0) with a random-weight model, per test module."""
    artifact = export_test_model(tmp_path_factory.mktemp("model") / "test.pt")
    settings = Settings(host="127.0.0.1", http_port=0, grpc_port=0, model=artifact, warmup=False)
    with running_server(settings) as srv:
        yield srv
