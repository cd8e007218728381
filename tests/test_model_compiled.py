"""The .pt2 artifact: the TorchScript artifact plus AOTInductor decoders, through the one load."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model import compiled
from model.config import ModelConfig
from model.export import export, load
from model.inference import Request
from model.network import NHumanModel
from service.predictor import Predictor
from service.settings import Settings
from tests.scenes import crowd

pytestmark = pytest.mark.slow  # AOTInductor compiles two decoders: about a minute

# Small, two node types, a short horizon: each type's decoder compiles in seconds.
CONFIG = ModelConfig(node_types=("PEDESTRIAN", "BICYCLE"), horizon=4, decoder_hidden=16, mixture_components=4)


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pt2")
    torch.manual_seed(3)
    model = NHumanModel(CONFIG)
    with torch.no_grad():
        model.node_models["BICYCLE"].mixture_head.bias.add_(0.5)  # types must not be mixed up
    source = folder / "m.pt"
    export(model, source, name="small", version="7", extra={"ade": 0.1})
    target = folder / "m.pt2"
    compiled.compile_artifact(source, target, log=lambda _: None)
    return source, target


def _scenes(n: int = 3) -> list[Request]:
    out = []
    for s in range(n):
        scene = crowd(5 + s, seed=s)
        agents = tuple(type(a)(a.id, "BICYCLE" if i % 2 else a.type, a.history) for i, a in enumerate(scene.agents))
        plans = scene.conditioning.plans[:, : CONFIG.horizon]
        out.append(Request(type(scene)(agents, type(scene.conditioning)("robot", plans)), num_samples=6, seed=s))
    return out


def _max_gap(a, b) -> float:
    return max(
        float(np.abs(x.samples - y.samples).max())
        for sa, sb in zip(a, b, strict=True)
        for x, y in zip(sa.predictions, sb.predictions, strict=True)
    )


def test_the_compiled_artifact_gives_the_torchscript_answers_to_float_rounding(artifacts):
    source, target = artifacts
    ts, pt2 = load(source, decoder="torchscript"), load(target)
    assert pt2.decoder == "compiled" and pt2.precision == "float32"
    assert {k: v for k, v in pt2.metadata.items() if k != "compiled"} == ts.metadata
    assert pt2.metadata["compiled"]["torch"] == torch.__version__
    requests = _scenes()
    assert _max_gap(ts.predict(requests), pt2.predict(requests)) < 1e-4
    # a scene alone or batched: the same answer (to float rounding), also with the samples split
    pt2.set_decoder_threads(2)
    assert _max_gap(pt2.predict(requests[1:2]), pt2.predict(requests)[1:2]) < 1e-5
    # most_likely runs the network's own loop
    ml = [Request(r.scene, most_likely=True) for r in requests]
    assert _max_gap(ts.predict(ml), pt2.predict(ml)) == 0.0


def test_the_compiled_decoder_is_chosen_or_refused_clearly(artifacts, monkeypatch):
    source, target = artifacts
    assert load(target, decoder="torchscript").decoder == "torchscript"
    with pytest.raises(ValueError, match=r"decoder: compiled needs a \.pt2 artifact"):
        load(source, decoder="compiled")
    with pytest.raises(ValueError, match="precision: bfloat16 is not available with the compiled decoder"):
        load(target, precision="bfloat16")
    monkeypatch.setattr(compiled, "cpu_flags", lambda: [])
    if compiled.read_network(target)[1]["compiled"]["cpu_flags"]:
        with pytest.raises(ValueError, match=r"was compiled for a CPU with .*compile it here"):
            load(target)


def test_the_service_serves_a_compiled_artifact_and_says_so(artifacts):
    _, target = artifacts
    predictor = Predictor(Settings(model=target, warmup=True))
    predictor.load()
    assert predictor.ready, predictor.error
    info = predictor.info()
    assert info["decoder"] == "compiled" and info["precision"] == "float32"
