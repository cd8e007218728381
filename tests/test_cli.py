"""The one `nhuman` command: `serve` is the service's, `predict` the client's."""

from __future__ import annotations

import pytest

from service.cli import main
from service.settings import Settings


def test_nhuman_predict_is_the_client_command(capsys):
    with pytest.raises(SystemExit) as info:
        main(["predict", "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert "usage: nhuman predict" in out and "--grpc" in out and "--plot" in out


def test_nhuman_predict_of_a_missing_file_fails_by_name(capsys, tmp_path):
    with pytest.raises(SystemExit) as info:
        main(["predict", str(tmp_path / "nope.json")])
    assert "nope.json" in str(info.value.code)


def test_nhuman_without_a_command_is_refused(capsys):
    with pytest.raises(SystemExit) as info:
        main([])
    assert info.value.code == 2
    assert "serve" in capsys.readouterr().err


def test_tune_malloc_sets_arenas_and_both_thresholds(monkeypatch) -> None:
    """Fixing the mmap threshold alone pins glibc's trim threshold at 128 KiB (every model
    step then returns its memory and faults it in again): both are set, with the arenas."""
    import ctypes

    from service import cli

    calls: list[tuple[int, int]] = []

    class FakeLibc:
        def mallopt(self, param: int, value: int) -> int:
            calls.append((param, value))
            return 1

    monkeypatch.setattr(ctypes, "CDLL", lambda name: FakeLibc())
    monkeypatch.setattr(cli.sys, "platform", "linux")
    cli.tune_malloc(Settings(malloc_arena_max=3, malloc_mmap_threshold=5 << 20, malloc_trim_threshold=70 << 20))
    assert sorted(calls) == [(-8, 3), (-3, 5 << 20), (-1, 70 << 20)]
    calls.clear()
    cli.tune_malloc(Settings(malloc_arena_max=0, malloc_mmap_threshold=0, malloc_trim_threshold=0))
    assert calls == []  # 0: glibc's own defaults
