"""Fixtures shared by the test modules."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.testing import export_test_model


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
