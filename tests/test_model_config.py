"""The one frozen config and the package boundaries."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import pytest

from model.config import ModelConfig

ROOT = Path(__file__).resolve().parents[1]


def test_defaults_are_the_papers():
    c = ModelConfig()
    assert (c.latent_variables, c.latent_values, c.mixture_components) == (2, 5, 16)
    assert (c.edge_hidden, c.edge_influence_hidden, c.history_hidden) == (8, 8, 32)
    assert (c.plan_hidden, c.future_hidden, c.decoder_hidden) == (32, 32, 128)
    assert (c.edge_combine, c.edge_influence, c.edge_radius) == ("sum", "bilstm", 3.0)
    assert (c.history_length, c.horizon, c.dt, c.max_speed) == (8, 12, 0.4, 12.42)
    assert c.num_latents == 25 and c.state_dim == 4
    assert c.frame == "world"  # the beyond-paper option is off


def test_config_is_frozen_and_round_trips_through_a_dict():
    c = ModelConfig(node_types=("A", "B"), edge_influence="max")
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.edge_radius = 1.0  # type: ignore[misc]
    assert ModelConfig.from_dict(c.to_dict()) == c
    assert c.edge_types == (("A", "A"), ("A", "B"), ("B", "A"), ("B", "B"))


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"edge_combine": "median"}, "edge_combine"),
        ({"edge_influence": "attention"}, "edge_influence"),
        ({"latent_values": 0}, "latent_values"),
        ({"edge_radius": -1.0}, "edge_radius"),
        ({"node_types": ()}, "node_types"),
        ({"node_types": ("A", "A")}, "node_types"),
        ({"use_acceleration": 1}, "use_acceleration"),
    ],
)
def test_invalid_config_names_the_field(changes, field):
    with pytest.raises(ValueError, match=f"^{field}:"):
        ModelConfig(**changes)


def test_from_dict_rejects_unknown_fields():
    with pytest.raises(ValueError, match="unknown fields"):
        ModelConfig.from_dict({"hidden": 3})


# Which top-level packages each package may import.
ALLOWED = {
    "model": {"model"},
    "training": {"model", "training"},
    "service": {"model", "service"},
    "clients": {"clients"},
}
PROJECT = set(ALLOWED)
# Single files allowed one more package: the `nhuman` command dispatches `predict` to the client.
EXTRA = {"service/cli.py": {"clients"}}


def imported_top_levels(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names & PROJECT


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_package_imports_stay_inside_their_boundaries(package):
    offenders = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        rel = str(path.relative_to(ROOT))
        bad = imported_top_levels(path) - ALLOWED[package] - EXTRA.get(rel, set())
        if bad:
            offenders[rel] = sorted(bad)
    assert offenders == {}


def test_model_package_imports_only_torch_numpy_and_the_standard_library():
    allowed = {"torch", "numpy", "model"}
    import sys

    std = set(sys.stdlib_module_names)
    for path in sorted((ROOT / "model").rglob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                tops = {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                tops = {node.module.split(".")[0]}
            else:
                continue
            assert tops <= allowed | std | {"__future__"}, (path, tops)
