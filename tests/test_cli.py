"""The one `nhuman` command: `serve` is the service's, `predict` the client's."""

from __future__ import annotations

import asyncio
import gc

import pytest

from service import cli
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


def test_serve_freezes_the_heap_before_the_predictor_reports_ready(monkeypatch) -> None:
    made: list = []

    class Stop(Exception):
        pass

    class Recording:
        def __init__(self, settings, predictor) -> None:
            made.append(predictor)

        async def start(self) -> None:
            raise Stop

    monkeypatch.setattr("service.server.Server", Recording)  # serve imports it when called
    with pytest.raises(Stop):
        asyncio.run(cli.serve(Settings(http_port=0, grpc_port=0)))
    assert made[0]._before_ready is cli.freeze_heap


@pytest.mark.parametrize("outcome", ["loads", "fails to load", "hook fails"])
def test_the_before_ready_hook_runs_once_loaded_and_before_ready(artifact, outcome) -> None:
    from model.export import load
    from service.predictor import Predictor

    seen: list[str] = []

    def hook() -> None:
        seen.append(predictor.state)  # still loading: nobody is told "ready" before it ran
        if outcome == "hook fails":
            raise RuntimeError("injected")

    def loader(path):
        if outcome == "fails to load":
            raise OSError("injected")
        return load(path)

    settings = Settings(model=artifact, warmup=False)
    predictor = Predictor(settings, loader=loader, before_ready=hook)
    predictor.load()
    if outcome == "fails to load":
        assert seen == [] and predictor.state == "failed"
    else:
        assert seen == ["loading"] and predictor.ready  # a failing hook is logged, not fatal


def test_freeze_heap_moves_the_tracked_objects_out_of_the_collectors_way() -> None:
    assert gc.get_freeze_count() == 0
    try:
        count = cli.freeze_heap()
        assert count == gc.get_freeze_count() > 1000  # pytest, torch and the service, at least
        assert len(gc.get_objects()) < count  # a full collection now walks far fewer
    finally:
        gc.unfreeze()
