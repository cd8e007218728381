"""The one TorchScript export and the one load.

TorchScript is deprecated upstream; it stays behind these two functions so that a
``torch.export`` path can replace it without touching callers. The artifact is a single
file: the scripted network plus ``nhuman.json`` (config, node and edge types, dt,
horizon, feature scaling, format version, name, version, free-form extras such as
metrics) stored inside the TorchScript zip.

A training checkpoint is something else: a plain dict (see `checkpoint_dict` and
`model_from_checkpoint`), never a pickled module.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch

from model import compiled
from model.config import ModelConfig
from model.inference import ScenePredictor
from model.network import FORMAT_VERSION, NHumanModel, parameter_count

METADATA_FILE = "nhuman.json"
# The single warning filtered: torch 2.13 deprecates TorchScript.
_TORCHSCRIPT_DEPRECATION = r"`torch\.jit\.(script|load|save)` is deprecated"


class ArtifactError(ValueError):
    """A model file that is missing, not a nhuman artifact, or of another format."""


@contextmanager
def _torchscript_quietly():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_TORCHSCRIPT_DEPRECATION, category=DeprecationWarning)
        yield


def metadata_for(model: NHumanModel, *, name: str, version: str, extra: dict[str, Any] | None = None) -> dict:
    cfg = model.config
    return {
        "format_version": FORMAT_VERSION,
        "name": name,
        "version": version,
        "config": cfg.to_dict(),
        "node_types": list(cfg.node_types),
        "edge_types": [list(e) for e in cfg.edge_types],
        "dt": cfg.dt,
        "horizon": cfg.horizon,
        "history_length": cfg.history_length,
        "edge_radius": cfg.edge_radius,
        "state_scale": [float(v) for v in model.state_scale],
        "parameters": parameter_count(model),
        "extra": extra or {},
    }


def script(model: NHumanModel) -> torch.jit.ScriptModule:
    """The network compiled to TorchScript (eval mode)."""
    with _torchscript_quietly():
        return torch.jit.script(model.eval())


def export(
    model: NHumanModel,
    path: str | Path,
    *,
    name: str,
    version: str,
    extra: dict[str, Any] | None = None,
) -> dict:
    """Write ``model`` as a self-contained TorchScript artifact; returns its metadata."""
    metadata = metadata_for(model, name=name, version=version, extra=extra)
    scripted = script(model)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    files = {METADATA_FILE: json.dumps(metadata, sort_keys=True, indent=1)}
    with _torchscript_quietly():
        torch.jit.save(scripted, str(path), _extra_files=files)
    return metadata


def load(path: str | Path, *, precision: str = "float32", decoder: str = "auto") -> ScenePredictor:
    """Load an artifact written by `export` (TorchScript, ``.pt``) or by
    `model.compiled.compile_artifact` (``.pt2``: the same plus AOTInductor decoders): a
    ready predictor with ``.metadata``.

    ``precision`` is the decoder's matmul precision (see `ScenePredictor.set_precision`),
    ``decoder`` the code that runs its loop (see `ScenePredictor.set_decoder`).
    """
    network, metadata, pt2 = _read(path)
    fast = compiled.CompiledDecoder(path, network, metadata) if pt2 else None
    return ScenePredictor(
        network,
        ModelConfig.from_dict(metadata["config"]),
        metadata,
        precision=precision,
        decoder=decoder,
        compiled=fast,
        frozen_weights=True,
    )


def _read(path: str | Path) -> tuple[torch.jit.ScriptModule, dict, bool]:
    """An artifact's TorchScript network (eval mode) and metadata, and whether it is a .pt2."""
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"model file {str(path)!r} does not exist")
    files = {METADATA_FILE: ""}
    pt2 = compiled.read_network(path) if compiled.is_compiled_artifact(path) else None  # (network, metadata)
    try:
        with _torchscript_quietly():
            network = torch.jit.load(pt2[0] if pt2 else str(path), map_location="cpu", _extra_files=files)
    except RuntimeError as exc:
        raise ArtifactError(f"model file {str(path)!r} is not a TorchScript archive: {exc}") from None
    if not files[METADATA_FILE]:
        raise ArtifactError(f"model file {str(path)!r} has no {METADATA_FILE}: not a nhuman artifact")
    metadata = json.loads(files[METADATA_FILE])
    if metadata.get("format_version") != FORMAT_VERSION:
        raise ArtifactError(
            f"model file {str(path)!r} has format version {metadata.get('format_version')}, "
            f"this code reads {FORMAT_VERSION}"
        )
    network.eval()
    if pt2:
        metadata = pt2[1]  # the TorchScript artifact's, plus what it was compiled for
    return network, metadata, pt2 is not None


def rebuild(
    source: str | Path, out: str | Path, *, extra: Callable[[dict[str, Any]], dict[str, Any]] | None = None
) -> dict:
    """Re-export an artifact under the current code: the same weights and metadata (``extra``:
    its extra metadata mapped through this, e.g. metrics rescored); returns the new metadata.

    TorchScript stores the network's code in the file, so a faster (or fixed) network
    reaches a shipped model only through this; the outputs agree to float rounding.
    """
    model, meta = network_from_artifact(source)
    kept = meta.get("extra") or {}
    return export(model, out, name=meta["name"], version=meta["version"], extra=extra(kept) if extra else kept)


def network_from_artifact(path: str | Path) -> tuple[NHumanModel, dict]:
    """An artifact's weights in the current code's eager network (evaluation, re-export),
    and the artifact's metadata."""
    network, metadata, _ = _read(path)
    model = NHumanModel(ModelConfig.from_dict(metadata["config"]))
    wanted = model.state_dict().keys()  # a scripted state dict also holds non-persistent buffers
    model.load_state_dict({k: v for k, v in network.state_dict().items() if k in wanted})
    return model.eval(), metadata


def checkpoint_dict(model: NHumanModel, **extra: Any) -> dict[str, Any]:
    """A training checkpoint: plain data only (config dict, state dict, format version)."""
    return {
        "format_version": FORMAT_VERSION,
        "config": model.config.to_dict(),
        "state_dict": model.state_dict(),
        **extra,
    }


def model_from_checkpoint(checkpoint: dict[str, Any]) -> NHumanModel:
    if checkpoint.get("format_version") != FORMAT_VERSION:
        raise ArtifactError(f"checkpoint format version {checkpoint.get('format_version')} is not {FORMAT_VERSION}")
    model = NHumanModel(ModelConfig.from_dict(checkpoint["config"]))
    model.load_state_dict(checkpoint["state_dict"])
    return model
