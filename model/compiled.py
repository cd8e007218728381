"""The sampling decoder compiled ahead of time: `torch.export`, then AOTInductor.

A ``.pt2`` nhuman artifact is a zip holding ``nhuman.json`` (the metadata of the
TorchScript artifact it was made from, plus the machine it was compiled on),
``network.pt`` (that TorchScript artifact: the encoders and `most_likely` run there) and
one AOTInductor package per node type, ``decoders/<index>.pt2``: that type's sampling
decoder, exported with the number of samples dynamic. Inductor writes code for the vector
instructions of the CPU it compiles on, so a package is refused on a CPU without them.

    python -m model.compiled model/artifacts/pedestrians.pt pedestrians.pt2
"""

from __future__ import annotations

import io
import json
import sys
import tempfile
import time
import warnings
import zipfile
from pathlib import Path

import torch
from torch import Tensor, nn

from model.network import NHumanModel

METADATA = "nhuman.json"
NETWORK = "network.pt"
_ISA_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_tile")


def cpu_flags() -> list[str]:
    """The vector-instruction flags of this CPU that Inductor's code may use."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return []
    line = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    have = set(line.split(":", 1)[-1].split())
    return [f for f in _ISA_FLAGS if f in have]


def is_compiled_artifact(path: str | Path) -> bool:
    """Whether ``path`` is a ``.pt2`` nhuman artifact (a zip with nhuman.json at its root)."""
    try:
        with zipfile.ZipFile(path) as z:
            return METADATA in z.namelist() and NETWORK in z.namelist()
    except (OSError, zipfile.BadZipFile):
        return False


class _SampleDecoder(nn.Module):
    """One node type's decoder in sampling mode, with the latent table and scale fixed."""

    def __init__(self, network: NHumanModel, type_index: int) -> None:
        super().__init__()
        self.node = list(network.node_models.values())[type_index]
        self.register_buffer("onehots", network.latent_onehots.clone())
        self.velocity_scale = network._velocity_scale()

    def forward(
        self, x: Tensor, rows: Tensor, latent: Tensor, start: Tensor, uniform: Tensor, normal: Tensor
    ) -> Tensor:
        return self.node.decode(x, self.onehots, rows, latent, start, self.velocity_scale, uniform, normal, False)


def _example(network: NHumanModel, rows: int = 64) -> tuple[Tensor, ...]:
    cfg = network.config
    x = torch.randn(8, next(iter(network.node_models.values())).x_dim)
    horizon = cfg.horizon
    return (
        x,
        torch.randint(0, 8, (rows,)).sort().values,
        torch.randint(0, cfg.latent_values**cfg.latent_variables, (rows,)),
        torch.randn(rows, 2),
        torch.rand(rows, horizon),
        torch.randn(rows, horizon, 2),
    )


def compile_artifact(source: str | Path, out: str | Path, *, log=print) -> dict:
    """Compile the TorchScript artifact ``source`` into the ``.pt2`` artifact ``out``: one
    AOTInductor package per node type (about a minute each). Returns the metadata written."""
    from model.export import load  # the one TorchScript load

    source, out = Path(source), Path(out)
    predictor = load(source, decoder="torchscript")
    network = NHumanModel(predictor.config).eval()
    wanted = network.state_dict().keys()  # a scripted state dict also holds non-persistent buffers
    network.load_state_dict({k: v for k, v in predictor.network.state_dict().items() if k in wanted})
    samples = torch.export.Dim("samples", min=2, max=1 << 20)
    agents = torch.export.Dim("agents", min=1, max=1 << 16)
    dynamic = ({0: agents}, {0: samples}, {0: samples}, {0: samples}, {0: samples}, {0: samples})
    metadata = {
        **predictor.metadata,
        "compiled": {"torch": torch.__version__, "cpu_flags": cpu_flags(), "decoders": len(network.node_models)},
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp, zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
        z.writestr(METADATA, json.dumps(metadata, sort_keys=True, indent=1))
        z.write(source, NETWORK)
        for i, name in enumerate(predictor.config.node_types):
            started = time.monotonic()
            with torch.no_grad(), warnings.catch_warnings():
                # torch's export and Inductor warn about torch's own deprecated internals; none is ours.
                for category in (DeprecationWarning, FutureWarning):
                    warnings.filterwarnings("ignore", category=category, module=r"torch(\.|$)")
                warnings.filterwarnings("ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated")
                module = _SampleDecoder(network, i).eval()
                program = torch.export.export(module, _example(network), dynamic_shapes=dynamic, strict=False)
                package = torch._inductor.aoti_compile_and_package(program, package_path=f"{tmp}/{i}.pt2")
            z.write(package, f"decoders/{i}.pt2")
            log(f"compiled the {name} decoder in {time.monotonic() - started:.0f} s")
    return metadata


class CompiledDecoder:
    """The per-type AOTInductor decoders of a ``.pt2`` artifact, called like the network's
    ``decode_samples`` (rows sorted by type; the same padding of narrow calls)."""

    def __init__(self, path: str | Path, network: torch.nn.Module, metadata: dict) -> None:
        missing = [f for f in metadata["compiled"]["cpu_flags"] if f not in cpu_flags()]
        if missing:
            raise ValueError(
                f"model: {str(path)!r} was compiled for a CPU with {', '.join(missing)}, which this one lacks: "
                "compile it here (python -m model.compiled) or serve the TorchScript artifact"
            )
        self._decoders = []
        with zipfile.ZipFile(path) as z, tempfile.TemporaryDirectory(prefix="nhuman-pt2-") as tmp:
            for i in range(metadata["compiled"]["decoders"]):
                target = Path(tmp) / f"{i}.pt2"
                target.write_bytes(z.read(f"decoders/{i}.pt2"))
                self._decoders.append(torch._inductor.aoti_load_package(str(target)))  # loaded: the file may go
        self.network = network
        self.dt = float(network.dt)
        self.min_rows = max(2, int(network.min_decoder_rows))  # the packages take 2 samples or more

    def decode_samples(
        self,
        x: Tensor,
        row_type: Tensor,
        sample_row: Tensor,
        latent: Tensor,
        start: Tensor,
        component_noise: Tensor,
        gaussian_noise: Tensor,
    ) -> Tensor:
        types = len(self._decoders)
        counts = torch.bincount(row_type, minlength=types).tolist()
        dec_counts = torch.bincount(row_type[sample_row], minlength=types).tolist()
        parts, row0, dec0 = [], 0, 0
        for i, (n, m) in enumerate(zip(counts, dec_counts, strict=True)):
            if m > 0:
                sl = slice(dec0, dec0 + m)
                args = [sample_row[sl] - row0, latent[sl], start[sl], component_noise[sl], gaussian_noise[sl]]
                if m < self.min_rows:  # as the network does: narrow calls repeat their last row
                    take = torch.arange(self.min_rows).clamp(max=m - 1)
                    args = [a[take] for a in args]
                actions = self._decoders[i](x[row0 : row0 + n].contiguous(), *args)
                parts.append(actions[:m])
            row0, dec0 = row0 + n, dec0 + m
        return torch.cumsum(torch.cat(parts, dim=0) * self.dt, dim=1)


def read_network(path: str | Path) -> tuple[io.BytesIO, dict]:
    """The TorchScript archive inside a ``.pt2`` artifact, and the artifact's metadata."""
    with zipfile.ZipFile(path) as z:
        return io.BytesIO(z.read(NETWORK)), json.loads(z.read(METADATA))


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit("usage: python -m model.compiled SOURCE.pt OUT.pt2")
    compile_artifact(sys.argv[1], sys.argv[2])
