"""The README and the configuration and errors docs tell the truth about the set-up commands, the
settings and the errors."""

from __future__ import annotations

import re
from pathlib import Path

from service.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
CONFIGURATION = (ROOT / "docs" / "configuration.md").read_text()
ERRORS = (ROOT / "docs" / "errors.md").read_text()


def test_readme_opens_with_the_two_set_up_commands():
    block = README.split("```sh", 1)[1].split("```", 1)[0]
    commands = [line.split("#")[0].strip() for line in block.strip().splitlines()]
    assert commands == ["make run", "make test"]
    makefile = (ROOT / "Makefile").read_text()
    assert re.search(r"^run:", makefile, re.M) and re.search(r"^test:", makefile, re.M)


def test_configuration_doc_holds_the_generated_table_of_the_operator_settings():
    from service.settings import OPERATOR_GROUPS, markdown_table

    block = CONFIGURATION.split("<!-- generated: python -m service.settings -->\n", 1)[1]
    block = block.split("<!-- end generated -->", 1)[0]
    assert block.strip() == markdown_table().strip(), "docs/configuration.md: run `python -m service.settings`"
    names = [n for group in OPERATOR_GROUPS.values() for n in group]
    assert len(names) == len(set(names)) <= 20
    assert set(names) <= set(Settings.model_fields)
    defaults = Settings()
    rows = dict(re.findall(r"^\| `(NHUMAN_[A-Z0-9_]+)` \| ([^|]+) \|", block, re.M))
    for name in names:
        shown = rows[f"NHUMAN_{name.upper()}"].strip().strip("`")
        value = getattr(defaults, name)
        if name == "model":
            assert value.name in shown
        elif isinstance(value, bool):
            assert shown == str(value).lower()
        else:
            assert shown == str(value), name


def test_an_internal_constant_in_the_environment_stops_the_start_with_the_reason(monkeypatch):
    import pytest

    monkeypatch.setenv("NHUMAN_MODEL_CONCURRENCY", "3")
    with pytest.raises(ValueError, match="NHUMAN_MODEL_CONCURRENCY: not a setting: model_concurrency is an internal"):
        Settings()
    monkeypatch.delenv("NHUMAN_MODEL_CONCURRENCY")
    monkeypatch.setenv("NHUMAN_MALLOC_ARENA_MAX", "2")
    with pytest.raises(ValueError, match="glibc reads MALLOC_ARENA_MAX itself"):
        Settings()
    monkeypatch.delenv("NHUMAN_MALLOC_ARENA_MAX")
    monkeypatch.setenv("NHUMAN_QUEUE_MAX", "7")
    assert Settings().queue_max == 7  # an operator setting
    assert Settings(model_concurrency=3).model_concurrency == 3  # internals are set in code


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    assert [line for line in ci.splitlines() if line and not line.startswith(("#", "set ", "cd "))] == ["make test-all"]
    makefile = (ROOT / "Makefile").read_text()
    assert "\ntest-all: test\n" in makefile, "make test-all must run make test first"
    assert "make test-all" in README, "the README names what CI runs"


def test_errors_doc_holds_the_generated_table_of_every_error():
    from service import errors

    block = ERRORS.split("<!-- generated: python -m service.errors -->\n", 1)[1].split("<!-- end generated -->", 1)[0]
    assert block.strip() == errors.markdown_table().strip(), "docs/errors.md: run `python -m service.errors`"
    tree = {errors.ServiceError, *_subclasses(errors.ServiceError)}
    assert tree - set(errors.ERRORS) == {errors.Unavailable, errors.RouteError}  # a base, and HTTP's own (by hand)
    assert "`http_error`" in ERRORS.split("<!-- end generated -->", 1)[1]
    assert "docs/errors.md" in README


def _subclasses(cls: type) -> set[type]:
    return {c for sub in cls.__subclasses__() for c in (sub, *_subclasses(sub))}
