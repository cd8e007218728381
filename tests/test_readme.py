"""The README and the configuration doc tell the truth about the set-up commands and the settings."""

from __future__ import annotations

import re
from pathlib import Path

from service.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
CONFIGURATION = (ROOT / "docs" / "configuration.md").read_text()


def test_readme_opens_with_the_two_set_up_commands():
    block = README.split("```sh", 1)[1].split("```", 1)[0]
    commands = [line.split("#")[0].strip() for line in block.strip().splitlines()]
    assert commands == ["make run", "make test"]
    makefile = (ROOT / "Makefile").read_text()
    assert re.search(r"^run:", makefile, re.M) and re.search(r"^test:", makefile, re.M)


def test_configuration_doc_lists_every_setting_with_its_default():
    rows = dict(re.findall(r"^\| `(NHUMAN_[A-Z0-9_]+)` \| ([^|]+) \|", CONFIGURATION, re.M))
    fields = Settings.model_fields
    assert set(rows) == {f"NHUMAN_{name.upper()}" for name in fields}
    defaults = Settings()
    for name in fields:
        shown = rows[f"NHUMAN_{name.upper()}"].strip().strip("`")
        value = getattr(defaults, name)
        if name == "model":
            assert value.name in shown
        elif isinstance(value, bool):
            assert shown == str(value).lower()
        else:
            assert shown == str(value), name


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    assert [line for line in ci.splitlines() if line and not line.startswith(("#", "set ", "cd "))] == ["make test"]
