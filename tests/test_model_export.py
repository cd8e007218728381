"""TorchScript artifacts and training checkpoints."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from model.config import ModelConfig
from model.export import ArtifactError, checkpoint_dict, export, load, model_from_checkpoint, rebuild
from model.graph import feature_scale
from model.inference import Request, ScenePredictor
from model.network import FORMAT_VERSION, NHumanModel
from tests.scenes import crowd

ARTIFACTS = Path(__file__).resolve().parents[1] / "model" / "artifacts"


def test_export_carries_its_metadata_and_loads_without_the_source_model(tmp_path):
    config = ModelConfig(edge_radius=2.5, horizon=10)
    torch.manual_seed(0)
    model = NHumanModel(config)
    model.state_scale.copy_(feature_scale(config, 2.0, 1.5, 1.0))
    path = tmp_path / "m.pt"
    meta = export(model, path, name="peds", version="1.2", extra={"ade": 0.3})
    loaded = load(path)
    assert loaded.metadata == meta
    assert meta["format_version"] == FORMAT_VERSION
    assert meta["node_types"] == ["PEDESTRIAN"] and meta["edge_types"] == [["PEDESTRIAN", "PEDESTRIAN"]]
    assert (meta["dt"], meta["horizon"], meta["edge_radius"]) == (0.4, 10, 2.5)
    assert meta["state_scale"] == [2.0, 2.0, 1.5, 1.5]
    assert meta["extra"] == {"ade": 0.3}
    assert loaded.config == config
    assert isinstance(loaded.network, torch.jit.ScriptModule)
    scene = crowd(4)
    scene = type(scene)(scene.agents, type(scene.conditioning)("robot", scene.conditioning.plans[:, :10]))
    request = Request(scene, num_samples=4, seed=9, horizon=10)
    [a] = loaded.predict([request])
    [b] = ScenePredictor(model.eval(), config).predict([request])
    for x, y in zip(a.predictions, b.predictions, strict=True):
        np.testing.assert_allclose(x.samples, y.samples, atol=1e-4)


def test_rebuild_keeps_weights_metadata_and_answers(tmp_path):
    config = ModelConfig(node_types=("PEDESTRIAN", "BICYCLE"))
    torch.manual_seed(1)
    model = NHumanModel(config)
    with torch.no_grad():
        model.node_models["BICYCLE"].mixture_head.bias.add_(0.5)  # types must not be mixed up
    export(model, tmp_path / "a.pt", name="mixed", version="3", extra={"note": "x"})
    rebuild(tmp_path / "a.pt", tmp_path / "b.pt")
    rebuild(tmp_path / "b.pt", tmp_path / "c.pt")  # a rebuilt artifact rebuilds too
    a, c = load(tmp_path / "a.pt"), load(tmp_path / "c.pt")
    assert c.metadata == a.metadata
    sa, sc = a.network.state_dict(), c.network.state_dict()
    assert sa.keys() == sc.keys() and all(torch.equal(sa[k], sc[k]) for k in sa)
    scene = crowd(6)
    agents = tuple(type(x)(x.id, "BICYCLE" if i % 2 else x.type, x.history) for i, x in enumerate(scene.agents))
    request = Request(type(scene)(agents, scene.conditioning), num_samples=5, seed=2)
    [pa], [pc] = a.predict([request]), c.predict([request])
    for x, y in zip(pa.predictions, pc.predictions, strict=True):
        np.testing.assert_allclose(x.samples, y.samples, atol=1e-5)


def test_load_rejects_a_missing_file(tmp_path):
    with pytest.raises(ArtifactError, match="does not exist"):
        load(tmp_path / "nope.pt")


def test_load_rejects_a_file_that_is_not_torchscript(tmp_path):
    path = tmp_path / "junk.pt"
    path.write_bytes(b"not a model")
    with pytest.raises(ArtifactError, match="not a TorchScript archive"):
        load(path)


def test_load_rejects_torchscript_without_nhuman_metadata(tmp_path):
    path = tmp_path / "other.pt"
    torch.jit.save(torch.jit.script(torch.nn.Linear(2, 2)), str(path))
    with pytest.raises(ArtifactError, match="not a nhuman artifact"):
        load(path)


def test_checkpoint_is_plain_data_and_round_trips(tmp_path):
    torch.manual_seed(1)
    model = NHumanModel(ModelConfig(node_types=("A", "B")))
    path = tmp_path / "ckpt.pt"
    torch.save(checkpoint_dict(model, epoch=3), path)
    ckpt = torch.load(path, weights_only=True)  # no pickled classes needed
    assert ckpt["epoch"] == 3 and ckpt["format_version"] == FORMAT_VERSION
    restored = model_from_checkpoint(ckpt)
    assert restored.config == model.config
    for (name, a), (_, b) in zip(model.state_dict().items(), restored.state_dict().items(), strict=True):
        assert torch.equal(a, b), name


_NUMBERED = re.compile(r"\b([A-Za-z_][A-Za-z_]*?)(\d+)\b")


def _canonical(code: str) -> str:
    """TorchScript's printed code with its numbered names (``h2``, ``_4``) renumbered by first
    appearance: the numbers depend on what the process scripted before, the code does not."""
    names: dict[str, str] = {}
    counts: dict[str, int] = {}

    def rename(match: re.Match) -> str:
        if match.group(0) not in names:
            base = match.group(1)
            counts[base] = counts.get(base, 0) + 1
            names[match.group(0)] = f"{base}#{counts[base]}"
        return names[match.group(0)]

    return _NUMBERED.sub(rename, code)


@pytest.mark.parametrize("name", ["pedestrians", "nba"])
def test_shipped_artifacts_carry_the_current_network_code(name, tmp_path):
    """TorchScript stores the network's code in the file, so a change to model/network.py
    (a speed-up, a fix) reaches a shipped model only by `python -m training reexport`.
    Every compiled method of every sub-module is compared with the current code's, both
    through an export and a load (which rename variables alike)."""
    shipped = load(ARTIFACTS / f"{name}.pt")
    export(NHumanModel(shipped.config), tmp_path / "current.pt", name="current", version="0")
    current = load(tmp_path / "current.pt").network
    old = dict(shipped.network.named_modules())
    stale = [
        f"{path or 'network'}.{method}"
        for path, module in current.named_modules()
        for method in module._c._method_names()
        if _canonical(old[path]._c._get_method(method).code) != _canonical(module._c._get_method(method).code)
    ]
    assert stale == [], f"{name}.pt predates model/network.py ({stale}): run python -m training reexport"
