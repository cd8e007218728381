"""The one `nhuman` command: `serve` is the service's, `predict` the client's."""

from __future__ import annotations

import pytest

from service.cli import main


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
