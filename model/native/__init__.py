"""The encoders' LSTMs and the decoder's loop in C++ (sampled futures and `most_likely`):
an optional accelerator for a loaded network.

The TorchScript artifact stays self-contained and is always enough to serve. Where a C++
compiler is present, `decoder.cpp` is compiled once against the installed torch (`make
install` and the Docker image do it ahead of time; otherwise the first load does, in about
10 s) and `NativeDecoder` then runs the masked history, edge and edge-influence LSTMs row by
row in one call each, and the decoder's loop: in float32 one fused loop per few dozen rows
that keeps their state in cache and computes only what sampling reads from the mixture head
(the logits and the chosen component's parameters); in bfloat16, the library's own
bfloat16 products with the cell and the sampling fused around them.
It reads the weights of the network it is given, eager or TorchScript, and in float32 gives
the TorchScript code's answer to float rounding (its exp differs in the last bits;
tests/test_native_decoder.py). Every row is computed alone, so a scene's answer does not
depend on what it is batched with, bit for bit.

The library is named by a hash of its source, the compiler flags and the torch version,
so a changed source or torch gets a fresh build, and a build is written to a temporary
name and renamed into place (concurrent builders cannot leave a torn file). Where:
``$NHUMAN_NATIVE_DIR`` if set; else ``model/native/build/`` next to this file, or, where
that is not writable (a system-wide install run by another user), the user's cache
(``$XDG_CACHE_HOME`` or ``~/.cache``, then ``nhuman/native/``); a library already built in
either is used.

    python -m model.native        # build it now; prints the library's path, or why it cannot
"""

from __future__ import annotations

import hashlib
import logging
import os
import subprocess
import tempfile
import threading
from pathlib import Path

import torch

from model.network import decoder_start_parts, edge_inputs, expected_future, mode_rows, pool_edges

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("decoder.cpp")
_lock = threading.Lock()
_state: dict[str, str | None] = {}  # "error": why the library is unavailable (None: loaded)


def _flags() -> list[str]:
    """Compiler flags for the vector units torch itself uses on this CPU: AVX-512 (the
    cell's pass takes 40% less time than with AVX2) or AVX2 with FMA. No fast-math: only
    -fno-trapping-math, which lets the clamps in the cell's loop vectorize."""
    flags = ["-O3", "-fno-trapping-math", "-std=c++20", "-fPIC", "-shared"]
    flags.append(f"-D_GLIBCXX_USE_CXX11_ABI={int(torch._C._GLIBCXX_USE_CXX11_ABI)}")  # torch's C++ ABI
    capability = torch.backends.cpu.get_cpu_capability()
    if capability == "AVX512":
        flags += ["-march=x86-64-v4", "-mprefer-vector-width=512"]
    elif capability == "AVX2":
        flags += ["-march=x86-64-v3"]
    return flags


PACKAGE_DIR = Path(__file__).with_name("build")


def _folders() -> list[Path]:
    """Where to look for the library, in order (see the module's docstring)."""
    if os.environ.get("NHUMAN_NATIVE_DIR"):
        return [Path(os.environ["NHUMAN_NATIVE_DIR"])]
    folders = [PACKAGE_DIR]
    try:
        cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
        folders.append(cache / "nhuman" / "native")
    except RuntimeError:  # no home directory
        pass
    return folders


def _writable(folder: Path) -> bool:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(folder, os.W_OK)


def library_path() -> Path:
    """Where the library for this source, these flags and this torch is: the first of the
    folders that holds it, else the first writable one (where `build` puts it)."""
    digest = hashlib.sha256()
    digest.update(SOURCE.read_bytes())
    digest.update(" ".join(_flags()).encode())
    digest.update(torch.__version__.encode())
    name = f"nhuman_decoder_{digest.hexdigest()[:16]}.so"
    folders = _folders()
    for folder in folders:
        if (folder / name).is_file():
            return folder / name
    return next((f for f in folders if _writable(f)), folders[0]) / name


def build() -> Path:
    """Compile the library unless it is there already; returns its path. Raises on failure."""
    target = library_path()
    if target.is_file():
        return target
    from torch.utils import cpp_extension

    target.parent.mkdir(parents=True, exist_ok=True)
    includes = [arg for path in cpp_extension.include_paths() for arg in ("-isystem", path)]
    libs = [f"-L{path}" for path in cpp_extension.library_paths()] + ["-lc10", "-ltorch_cpu"]
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        out = Path(tmp) / target.name
        command = [os.environ.get("CXX", "c++"), *_flags(), *includes, str(SOURCE), "-o", str(out), *libs]
        try:
            done = subprocess.run(command, capture_output=True, text=True, timeout=600)
        except FileNotFoundError:
            raise RuntimeError(f"no C++ compiler ({command[0]!r}; set CXX)") from None
        if done.returncode != 0:
            raise RuntimeError(f"compiling {SOURCE.name} failed:\n{done.stderr.strip()[-2000:]}")
        os.replace(out, target)
    return target


def unavailable_reason() -> str | None:
    """None once the library is loaded (built first if need be), else why it cannot be.
    Tried once per process; the answer is kept."""
    with _lock:
        if "error" not in _state:
            try:
                torch.ops.load_library(str(build()))
                _state["error"] = None
            except Exception as exc:  # no compiler, a failed build: the TorchScript decoder serves
                _state["error"] = str(exc).strip() or type(exc).__name__
                log.warning("native decoder unavailable, using the TorchScript decoder: %s", _state["error"])
        return _state["error"]


def available() -> bool:
    return unavailable_reason() is None


def bfloat16_available() -> bool:
    """Whether the library runs its bfloat16 matmuls here (it is loaded and the CPU has
    AVX-512 BF16)."""
    return available() and bool(torch.ops.nhuman.bfloat16_supported())


class NativeDecoder:
    """`sample_latent`, `decode_samples` and `most_likely` of a network
    (`model.network.NHumanModel` or its TorchScript export), with the encoders' masked
    LSTMs (`encode`) and each node type's decoder loop in C++. Inference only (no gradients).

    ``bfloat16``: the loop's two products take bfloat16 weights and hidden state (float32
    sums) in the library's own kernel; everything else stays float32. Needs AVX-512 BF16
    (`bfloat16_available`)."""

    def __init__(self, network: torch.nn.Module, *, bfloat16: bool = False) -> None:
        reason = unavailable_reason()
        if reason is not None:
            raise RuntimeError(f"native decoder: {reason}")
        if bfloat16 and not bfloat16_available():
            raise RuntimeError("native decoder: bfloat16 needs a CPU with AVX-512 BF16")
        self.network = network
        self.node_models = list(network.node_models.children())
        self.bfloat16 = bfloat16

    @torch.inference_mode()
    def decode_samples(
        self,
        x: torch.Tensor,
        row_type: torch.Tensor,
        sample_row: torch.Tensor,
        latent: torch.Tensor,
        start_action: torch.Tensor,
        component_noise: torch.Tensor,
        gaussian_noise: torch.Tensor,
        *,
        threads: int = 1,
    ) -> torch.Tensor:
        """The network's `decode_samples`: samples (rows sorted by type) -> positions (R, S, 2),
        on up to ``threads`` threads (`decoder_parts`; the answer does not depend on them)."""
        actions = self._decode(
            x, row_type, sample_row, latent, start_action, component_noise, gaussian_noise, False, threads
        )
        return torch.cumsum(actions * self.network.dt, dim=1)

    @torch.inference_mode()
    def most_likely(self, *inputs: torch.Tensor, horizon: int, threads: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """The network's `most_likely` (the encoders, then this decoder with the most probable
        component's mean at each step, for every latent value or the most probable one)
        on up to ``threads`` threads -> positions (B, S, 2), latent (B,)."""
        net = self.network
        x = self.encode(*inputs)
        row_type = inputs[5]
        logits = self._prior_logits(x, row_type)
        latent = (logits.argmax(dim=-1) * net.latent_digits).sum(dim=-1)
        expected = net.expected_most_likely
        rows, values = mode_rows(x.shape[0], net.latent_onehots.shape[0], latent, expected)
        unused = x.new_zeros(rows.shape[0], horizon)  # the mode takes no noise
        actions = self._decode(
            x,
            row_type,
            rows,
            values,
            inputs[0][:, -1, 2:4][rows],
            unused,
            unused.unsqueeze(-1).expand(-1, -1, 2),
            True,
            threads,
        )
        positions = torch.cumsum(actions * net.dt, dim=1)
        if expected:
            positions = expected_future(positions, net.joint_log_prior(logits))
        return positions, latent

    @torch.inference_mode()
    def sample_latent(
        self, *inputs: torch.Tensor, sample_row: torch.Tensor, latent_noise: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The network's `sample_latent`: the encoders, then z ~ p(z|x) by Gumbel-max ->
        x (B, X), latent (R,), start action (R, 2)."""
        net = self.network
        x = self.encode(*inputs)
        log_p = torch.log_softmax(self._prior_logits(x, inputs[5]), dim=-1)  # (B, N_K, K_z)
        digits = (log_p[sample_row] + latent_noise).argmax(dim=-1)  # (R, N_K)
        return x, (digits * net.latent_digits).sum(dim=-1), inputs[0][:, -1, 2:4][sample_row]

    def _prior_logits(self, x: torch.Tensor, row_type: torch.Tensor) -> torch.Tensor:
        """The network's `prior_logits`, each type's rows padded to 16 or more (the last one
        repeated) so that MKL's narrow path, which rounds otherwise, is never taken."""
        parts: list[torch.Tensor] = []
        for node_model, (start, n) in zip(self.node_models, self.network._spans(row_type), strict=True):
            if n > 0:
                (rows,) = _widened(x[start : start + n], width=self.network.min_decoder_rows)
                parts.append(node_model.prior_logits(rows)[:n])
        return torch.cat(parts, dim=0)

    @torch.inference_mode()
    def encode(
        self,
        history: torch.Tensor,
        history_mask: torch.Tensor,
        neighbors: torch.Tensor,
        neighbor_count: torch.Tensor,
        edge_mask: torch.Tensor,
        row_type: torch.Tensor,
        plan: torch.Tensor,
        plan_mask: torch.Tensor,
    ) -> torch.Tensor:
        """The network's `encode` with its masked LSTMs (`model.network.TypedLSTM`: history,
        edge and edge-influence encoders) in C++ -> x (B, X). The network's own code for the
        plan encoder (one oneDNN call) and everything else."""
        net = self.network
        scale = net.state_scale
        history_s, neighbors_s = history / scale, neighbors / scale
        parts: list[torch.Tensor] = []
        for node_model, (start, n) in zip(self.node_models, net._spans(row_type), strict=True):
            if n == 0:
                continue
            sl = slice(start, start + n)
            own, _ = _lstm(node_model.history_encoder, history_s[sl].unsqueeze(0), history_mask[sl].unsqueeze(0))
            edges = _edges(
                node_model, history_s[sl], history_mask[sl], neighbors_s[sl], neighbor_count[sl], edge_mask[sl]
            )
            parts.append(torch.cat([own[0], edges], dim=-1))
        plan_code = net.encode_plan(plan / scale, plan_mask)
        return torch.cat([torch.cat(parts, dim=0), plan_code], dim=-1)

    def _decode(
        self,
        x: torch.Tensor,
        row_type: torch.Tensor,
        rows_of: torch.Tensor,
        latent: torch.Tensor,
        start_action: torch.Tensor,
        component_noise: torch.Tensor,
        gaussian_noise: torch.Tensor,
        mode: bool,
        threads: int = 1,
    ) -> torch.Tensor:
        """Decoder rows (sorted by type) through their type's C++ loop -> actions (R, S, 2) in m/s.

        One call per node type (`nhuman::decode_rows`), which decodes the type's rows in parts
        of at most `MAX_PART_ROWS` on up to ``threads`` threads of its own, without the GIL.
        The network's own spans, and its `decoder_start_parts` (the products of each type's
        `_start`), once per call; the per-row gather of `_start` in C++. The weights are read
        on every call: an eager network being trained is read as it is now.

        A scene's answer does not depend on its batch company, bit for bit: every matrix
        product before the loop is at least 16 columns wide (the nodes and the prior are padded
        here by repeating their last row), where MKL computes each column the same way
        whatever the width (its paths for 1 and for 2 to 15 columns round differently);
        the C++ loop computes each row alone; and the encoders and prior before it
        (`encode`, `_prior_logits`) work row by row or on 16 rows or more too.
        tests/test_service_load.py and tests/test_native_decoder.py pin it for both precisions.
        """
        net = self.network
        velocity_scale = net._velocity_scale()
        parts: list[torch.Tensor] = []
        spans = zip(net._spans(row_type), net._spans(row_type[rows_of]), strict=True)
        for node_model, ((start, _), (dstart, m)) in zip(self.node_models, spans, strict=True):
            if m == 0:
                continue
            part = slice(dstart, dstart + m)
            rows = rows_of[part] - start
            # Only the nodes these rows come from (at least 16, see above).
            first, last = int(rows.min()), int(rows.max())
            (nodes,) = _widened(x[start + first : start + last + 1], width=net.min_decoder_rows)
            scale = node_model.gate_scale
            gx, gz, hx, hz = decoder_start_parts(
                node_model.decoder_input.weight * scale,
                node_model.decoder_input.bias.unsqueeze(1) * scale,
                node_model.decoder_init.weight,
                node_model.decoder_init.bias.unsqueeze(1),
                node_model.x_dim,
                nodes,
                net.latent_onehots,
            )
            head = node_model.mixture_head
            used, pieces = decoder_parts(m, threads)
            actions = torch.ops.nhuman.decode_rows(
                gx,
                gz,
                hx,
                hz,
                rows - first,
                latent[part],
                start_action[part].t() / velocity_scale,
                node_model.decoder_recurrent.weight * node_model.gate_scale,  # cell part doubled
                head.weight,
                head.bias.unsqueeze(1),
                component_noise[part].t(),
                gaussian_noise[part].permute(1, 2, 0),
                node_model.log_sigma_min,
                node_model.log_sigma_max,
                node_model.max_speed / velocity_scale,
                mode,
                self.bfloat16,
                pieces,
                used,
            )  # (S, 2, m)
            parts.append(actions.permute(2, 0, 1))
        return torch.cat(parts, dim=0) * velocity_scale  # (R, S, 2)


# A decoder call's rows are cut into parts, taken one at a time by the decoder's threads
# (the C++ loop's own here; the TorchScript loop's in model.inference).
MIN_PART_ROWS = 64  # decoder samples per thread below which splitting costs more than it saves
# Most decoder samples per part: a call over more is cut into parts, so that the threads
# share the work evenly and bfloat16's step state stays in a core's L2 cache.
MAX_PART_ROWS = 256


def decoder_parts(samples: int, threads: int) -> tuple[int, int]:
    """(threads, parts) to decode this many samples with: at least `MIN_PART_ROWS` samples
    per thread and at most `MAX_PART_ROWS` per part, parts a multiple of the threads (the
    threads take parts one at a time until none is left)."""
    threads = max(1, min(threads, samples // MIN_PART_ROWS))
    per_thread = -(-samples // (threads * MAX_PART_ROWS))  # ceil
    return threads, threads * per_thread


def _widened(*tensors: torch.Tensor, width: int) -> tuple[torch.Tensor, ...]:
    """The tensors (of one length along dim 0) with their last entry repeated up to ``width``
    entries, as they are if already that long: products of fewer than 16 columns take MKL's
    narrow paths, which round otherwise than the wide one (the callers drop the copies)."""
    n = tensors[0].shape[0]
    if n >= width:
        return tensors
    take = torch.arange(width).clamp(max=n - 1)
    return tuple(t[take] for t in tensors)


def _lstm(module: torch.nn.Module, x: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A `model.network.TypedLSTM` (its weights as they are now) over x, mask, in C++."""
    return torch.ops.nhuman.masked_lstm(x, mask, module.weight_ih, module.weight_hh, module.bias, module.gate_scale)


def _edges(
    node_model: torch.nn.Module,
    history: torch.Tensor,
    history_mask: torch.Tensor,
    neighbors: torch.Tensor,
    neighbor_count: torch.Tensor,
    edge_mask: torch.Tensor,
) -> torch.Tensor:
    """`model.network.NodeModel.encode_edges` with its LSTMs in C++: -> (B, edge influence dim)."""
    edge_in, mask = edge_inputs(history, history_mask, neighbors, neighbor_count, node_model.edge_combine_mean)
    encoded, _ = _lstm(node_model.edge_encoders, edge_in, mask)
    encoded = encoded.transpose(0, 1)  # (B, K, He)
    if node_model.edge_influence != "bilstm":
        return pool_edges(encoded, edge_mask, node_model.edge_influence == "max")
    fh, fc = _lstm(node_model.edge_influence_forward, encoded.unsqueeze(0), edge_mask.unsqueeze(0))
    bh, bc = _lstm(node_model.edge_influence_backward, encoded.flip(1).unsqueeze(0), edge_mask.flip(1).unsqueeze(0))
    return torch.cat([fh[0], bh[0], fc[0], bc[0]], dim=-1)


def main() -> None:
    reason = unavailable_reason()  # builds, then loads: a library that cannot be loaded fails here
    if reason is not None:
        raise SystemExit(f"native decoder: cannot build or load {SOURCE}: {reason}")
    print(f"native decoder: {library_path()}")


if __name__ == "__main__":
    main()
