"""Scenes in, sampled futures out: graph building, seeded noise, one network call.

`ScenePredictor` wraps a network (eager `NHumanModel` or its TorchScript export) and
is what the service and the evaluation call. Several scenes go through ONE forward
call; each scene draws its noise from its own ``torch.Generator`` seeded with that
scene's seed, so a scene's answer does not depend on what it was batched with. Noise is
drawn per agent and shared by its plans (common random numbers), so the futures under
two plans differ because of the plans, not because of the draw.
"""

from __future__ import annotations

import itertools
import secrets
import threading
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model import native
from model.config import ModelConfig
from model.graph import GraphBatch, Scene, build_batch
from model.native import MAX_PART_ROWS as MAX_PART_ROWS  # the decoder's split, shared by both loops
from model.native import MIN_PART_ROWS as MIN_PART_ROWS
from model.native import NativeDecoder, decoder_parts
from model.network import latent_from_uniform

PRECISIONS = ("float32", "bfloat16")
DECODERS = ("auto", "native", "torchscript", "compiled")
# How the N samples of one agent draw z ~ p(z|x) (each by the inverse CDF of a uniform):
# "stratified" (the default): one uniform in each 1/N of [0, 1), in a random order, so every
# sample is still a draw from the model and the set holds each latent value in proportion to
# p(z|x) (a value of probability p gets N * p samples, off by less than 2), not by chance;
# "independent": N independent uniforms (the paper's sampling).
LATENT_SAMPLINGS = ("stratified", "independent")


def native_bfloat16() -> bool:
    """Whether oneDNN takes bfloat16 here (plain AVX-512 counts: oneDNN's own check, not the
    same as bfloat16 arithmetic; `cpu_has_bfloat16` asks for that too)."""
    return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())


def hardware_bfloat16() -> bool:
    """Whether this CPU does bfloat16 arithmetic itself (AVX-512 BF16 or AMX)."""
    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:  # a torch without these probes: read the kernel's flags
        try:
            flags = Path("/proc/cpuinfo").read_text()
        except OSError:
            return False
        return "avx512_bf16" in flags or "amx_bf16" in flags


def cpu_has_bfloat16() -> bool:
    """Whether torch multiplies bfloat16 natively here: the CPU has AVX-512 BF16 or AMX, and
    torch is not held below them (``ATEN_CPU_CAPABILITY=avx2``, ``ONEDNN_MAX_CPU_ISA=AVX2``).
    Otherwise torch emulates bfloat16 matmuls, several times slower than float32."""
    return hardware_bfloat16() and torch.backends.cpu.get_cpu_capability() == "AVX512" and native_bfloat16()


def resolve_precision(precision: str, decoder: str = "auto") -> str:
    """The precision a predictor runs for a wanted one and a wanted decoder: "auto" ->
    "bfloat16" where the C++ decoder's own bfloat16 kernel runs here (AVX-512 BF16; its
    answers stay independent of the batch company, unlike the TorchScript loop's bfloat16)
    and the decoder is not pinned to "torchscript", else "float32"; others as given."""
    if precision == "auto":
        fast = decoder != "torchscript" and cpu_has_bfloat16() and native.bfloat16_available()
        return "bfloat16" if fast else "float32"
    if precision not in PRECISIONS:
        raise ValueError(f"precision: {precision!r} is not one of {('auto', *PRECISIONS)}")
    return precision


@dataclass(frozen=True)
class AgentPrediction:
    agent_id: str
    plan_index: int | None
    samples: np.ndarray  # (N, S, 2) float32 positions in metres (world frame)
    latent: np.ndarray  # (N,) int64 joint latent index of each sample


@dataclass(frozen=True)
class ScenePrediction:
    edges: list[tuple[str, str]]  # undirected edges as pairs of agent ids
    predictions: list[AgentPrediction]  # per modeled agent, per plan, in input order


@dataclass(frozen=True)
class Request:
    """One scene to predict and how."""

    scene: Scene
    num_samples: int = 20
    horizon: int | None = None  # None: the model's
    most_likely: bool = False
    seed: int | None = None  # None: a fresh random seed


class ScenePredictor:
    """Predicts futures of many scenes in one network call."""

    def __init__(
        self,
        network: torch.nn.Module,
        config: ModelConfig,
        metadata: dict | None = None,
        *,
        precision: str = "float32",
        decoder_threads: int = 1,
        decoder: str = "auto",
        compiled=None,
        frozen_weights: bool = False,
        latent_sampling: str = "stratified",
    ) -> None:
        """``frozen_weights``: the network's weights never change (a loaded artifact), so the
        C++ code reads them once, not on every call (an eager network in training: False).
        ``latent_sampling``: how an agent's samples draw z, see `LATENT_SAMPLINGS`."""
        if not hasattr(network, "decode_samples"):
            raise ValueError(
                "the network has no decode_samples: an artifact exported by older code; "
                "rebuild it with python -m training reexport"
            )
        self.latent_sampling = latent_sampling
        self.network = network
        self._frozen_weights = frozen_weights
        self._compiled = compiled  # a model.compiled.CompiledDecoder (a .pt2 artifact's), or None
        self._use_compiled = False
        self.config = config
        self.metadata = metadata or {}
        self._native: NativeDecoder | None = None
        self._precision_wanted = precision
        self.precision = "float32"
        self.set_decoder(decoder)  # and the precision
        self._pool: ThreadPoolExecutor | None = None
        self.set_decoder_threads(decoder_threads)

    @property
    def latent_sampling(self) -> str:
        """How an agent's samples draw z: one of `LATENT_SAMPLINGS`."""
        return self._latent_sampling

    @latent_sampling.setter
    def latent_sampling(self, value: str) -> None:
        if value not in LATENT_SAMPLINGS:
            raise ValueError(f"latent_sampling: {value!r} is not one of {LATENT_SAMPLINGS}")
        self._latent_sampling = value

    def set_decoder(self, decoder: str) -> None:
        """Which code runs the decoder's loop, for samples and for `most_likely`: "native"
        (C++, `model.native`, with the encoders and the prior, and its own bfloat16 kernel;
        benchmarks/results/*/floor.md times both), "torchscript" (the network's
        own code) or "auto" (native where it builds, and for bfloat16 where the CPU has
        AVX-512 BF16). In float32 the two give the same answer to float rounding; a
        predictor always uses one, so a request replays exactly. Raises (and changes
        nothing) for "native" where the C++ code cannot be built or cannot run the
        precision. A wanted precision of "auto" is resolved anew for the decoder."""
        if decoder not in DECODERS:
            raise ValueError(f"decoder: {decoder!r} is not one of {DECODERS}")
        if decoder == "compiled" or (decoder == "auto" and self._compiled is not None):
            self._set_compiled(decoder)
            return
        precision = resolve_precision(self._precision_wanted, decoder)
        bfloat16 = precision == "bfloat16"
        if bfloat16 and not cpu_has_bfloat16():
            why = (
                "torch is held below them here (ATEN_CPU_CAPABILITY or ONEDNN_MAX_CPU_ISA)"
                if hardware_bfloat16()
                else "this one has neither"
            )
            raise ValueError(
                f"precision: bfloat16 needs a CPU with bfloat16 arithmetic (AVX-512 BF16 or AMX); {why}, so torch "
                "would emulate it, several times slower than float32: use float32 or auto"
            )
        wanted = decoder == "native" or (
            decoder == "auto" and (native.bfloat16_available() if bfloat16 else native.available())
        )
        # May raise: nothing is set yet.
        fast = NativeDecoder(self.network, bfloat16=bfloat16, frozen=self._frozen_weights) if wanted else None
        self._decoder_wanted = decoder
        self.precision = precision
        for node_model in self.network.node_models.children():
            node_model.bfloat16_decoder = bfloat16
        self._use_compiled = False
        self._native = fast  # last: a predict on another thread reads it once

    def _set_compiled(self, decoder: str) -> None:
        """The AOTInductor decoders of a .pt2 artifact, float32 only."""
        if self._compiled is None:
            raise ValueError("decoder: compiled needs a .pt2 artifact (python -m model.compiled)")
        if self._precision_wanted == "bfloat16":
            raise ValueError("precision: bfloat16 is not available with the compiled decoder: use float32 or auto")
        self._decoder_wanted = decoder
        self.precision = "float32"
        for node_model in self.network.node_models.children():
            node_model.bfloat16_decoder = False
        self._native = None
        self._use_compiled = True

    @property
    def decoder(self) -> str:
        """The decoder in use: "compiled", "native" or "torchscript"."""
        if self._use_compiled:
            return "compiled"
        return "native" if self._native is not None else "torchscript"

    def set_decoder_threads(self, threads: int) -> None:
        """Split the decoder's samples between this many threads (each at torch's intra-op
        thread count; TorchScript and the C++ loop release the GIL), for calls with at least
        ``MIN_PART_ROWS`` samples per thread: the C++ loop's own (the library's helper threads), the
        TorchScript loop's in a Python pool. Samples never interact in the decoder: with the
        C++ loop the answer is the same bit for bit, with the TorchScript loop to float
        rounding (narrower matrices; a given call's split is fixed, so the same request alone
        still replays bit for bit). 1: one thread."""
        if threads < 1:
            raise ValueError(f"decoder_threads: must be at least 1, got {threads}")
        if self._pool is not None:
            self._pool.shutdown(wait=True)
        self._pool = ThreadPoolExecutor(threads - 1, thread_name_prefix="nhuman-decoder") if threads > 1 else None
        self.decoder_threads = threads

    def set_precision(self, precision: str) -> None:
        """ "float32" (default), "bfloat16" or "auto" for the decoder's matmuls.

        bfloat16 needs the CPU's AVX-512 BF16 or AMX units (without them it is emulated and
        slower). With the native decoder both of the loop's matmuls run in bfloat16 (float32
        sums) in its own kernel; with the TorchScript one, the recurrent matmul through
        oneDNN. A sample moves by a few mm, and accuracy on held-out data does not change
        (benchmarks/results/xeon-avx512-amx/precision.md). "auto" is bfloat16 where the native kernel runs
        (`resolve_precision`), float32 elsewhere. It is an inference option: the model is
        unchanged. Raises (and changes nothing) where the decoder cannot run it.
        """
        resolve_precision(precision, "torchscript")  # a name it knows (and nothing built for it)
        before = self._precision_wanted
        self._precision_wanted = precision
        try:
            self.set_decoder(self._decoder_wanted)
        except Exception:
            self._precision_wanted = before
            raise

    def predict(
        self, requests: Sequence[Request], *, validated: bool = False, decoder_threads: int | None = None
    ) -> list[ScenePrediction]:
        """Predict every request; all must share the horizon and the output mode.

        Raises model.graph.SceneError naming the field of an unusable scene. ``validated``:
        the caller has already passed every scene through `model.graph.validate_scene` with
        this model's config and the requests' horizon (the service does, field by field, before
        queueing), so it is not done again here. ``decoder_threads``: split this call's decoder
        samples between at most this many threads (None: `set_decoder_threads`'s count; never
        more than that); the answer does not depend on it.
        """
        if not requests:
            return []
        horizon = self._horizon(requests[0])
        mode = requests[0].most_likely
        for r in requests:
            if self._horizon(r) != horizon or r.most_likely != mode:
                raise ValueError("predict: requests of one call must share horizon and output mode")
        batch = build_batch([r.scene for r in requests], self.config, horizon=horizon, validate=not validated)
        threads = (
            self.decoder_threads if decoder_threads is None else min(max(1, decoder_threads), self.decoder_threads)
        )
        with torch.inference_mode():
            if mode:
                inputs = batch.network_inputs()
                fast = self._native  # read once: set_decoder may run on another thread
                if fast is not None:
                    positions, latent = fast.most_likely(*inputs, horizon=horizon, threads=threads)
                else:
                    positions, latent = self.network.most_likely(*inputs, horizon)
                per_row = np.ones(batch.num_rows, dtype=np.int64)
            else:
                per_row = np.array([requests[s].num_samples for s in batch.row_scene], dtype=np.int64)
                noise = self._noise(requests, batch, per_row, horizon)
                positions, latent = self._sample(batch.network_inputs(), noise, threads)
        positions = positions.numpy()
        latent = latent.numpy()
        return self._split(requests, batch, positions, latent, per_row)

    def _sample(
        self, inputs: tuple[torch.Tensor, ...], noise: tuple[torch.Tensor, ...], threads: int
    ) -> tuple[torch.Tensor, ...]:
        sample_row, latent_noise, component_noise, gaussian_noise = noise
        fast = self._native  # read once: set_decoder may run on another thread
        row_type = inputs[5]
        if fast is not None:  # the C++ loop splits the samples between its own threads
            x, latent, start, starts = fast.encode_latent(*inputs, sample_row=sample_row, latent_noise=latent_noise)
            positions = fast.decode_samples(
                x, row_type, sample_row, latent, start, component_noise, gaussian_noise, threads=threads, starts=starts
            )
            return positions, latent
        total = sample_row.shape[0]
        threads, parts = decoder_parts(total, threads if self._pool is not None else 1)
        decode = self._compiled.decode_samples if self._use_compiled else self.network.decode_samples
        # The artifact's encoders and prior, and this code's draw of z: the sampler is the
        # predictor's, whichever code an artifact carries.
        net = self.network
        x = net.encode(*inputs)
        latent = latent_from_uniform(net.prior_logits(x, row_type), sample_row, latent_noise, net.latent_digits)
        start = inputs[0][:, -1, 2:4][sample_row]
        if parts <= 1:
            return decode(x, row_type, sample_row, latent, start, component_noise, gaussian_noise), latent
        bounds = [total * i // parts for i in range(parts + 1)]
        pieces = list(itertools.pairwise(bounds))
        done: list[torch.Tensor | None] = [None] * parts
        todo = iter(range(parts))
        lock = threading.Lock()

        def work() -> None:
            """Decode parts until none is left. Parts are taken, not assigned, so a thread that
            the OS gives less CPU (the event loop's, under load) takes fewer; a part's answer
            does not depend on which thread decodes it."""
            with torch.inference_mode():  # thread-local: the pool's threads need their own
                while True:
                    with lock:
                        i = next(todo, None)
                    if i is None:
                        return
                    a, b = pieces[i]
                    part = (sample_row[a:b], latent[a:b], start[a:b], component_noise[a:b], gaussian_noise[a:b])
                    try:
                        done[i] = decode(x, row_type, *part)
                    except BaseException:
                        with lock:  # the call has failed: the other threads take no more parts
                            for _ in todo:
                                pass
                        raise

        helpers = [self._pool.submit(work) for _ in range(threads - 1)] if self._pool is not None else []
        try:
            work()
        finally:
            # A helper still queued (behind another call's: the pool is shared) is not needed:
            # cancelled, it never runs. The others are waited for: none outlives the call.
            helpers = [f for f in helpers if not f.cancel()]
            wait(helpers)
        for f in helpers:
            f.result()  # a helper's error is this call's
        return torch.cat([d for d in done if d is not None], dim=0), latent

    def _horizon(self, request: Request) -> int:
        return self.config.horizon if request.horizon is None else request.horizon

    def _noise(
        self, requests: Sequence[Request], batch: GraphBatch, per_row: np.ndarray, horizon: int
    ) -> tuple[torch.Tensor, ...]:
        """Per-scene seeded noise, laid out in the batch's row order."""
        stratified = self.latent_sampling == "stratified"
        # Each modeled agent once, sorted by scene, then agent: the order its noise is drawn in.
        base = int(batch.row_agent.max(initial=0)) + 1
        row_keys = batch.row_scene * base + batch.row_agent
        keys = np.unique(row_keys)
        agents_of_scene = np.bincount(keys // base, minlength=len(requests)).tolist()
        latents: list[torch.Tensor] = []
        components: list[torch.Tensor] = []
        gaussians: list[torch.Tensor] = []
        samples_of_key: list[int] = []
        for s, request in enumerate(requests):
            seed = secrets.randbits(63) if request.seed is None else request.seed
            gen = torch.Generator().manual_seed(int(seed))
            agents, n = agents_of_scene[s], request.num_samples
            # Uniform for the latent and the mixture components, normal for the rest: drawn and
            # transformed scene by scene (an element's rounding must not depend on the batch).
            uniform = torch.rand(agents * n, 1 + horizon, generator=gen)
            gaussians.append(torch.randn(agents * n, horizon, 2, generator=gen))
            u = uniform[:, 0]
            if stratified:  # one uniform in each 1/n of [0, 1) per agent, in a random order
                strata = torch.rand(agents, n, generator=gen).argsort(dim=1).reshape(-1)
                u = ((strata + u) / n).clamp_(max=1.0 - 1e-7)
            latents.append(u)
            components.append(uniform[:, 1:])
            samples_of_key += [n] * agents
        # Every row's N noise rows (its agent's: shared by its plans), in row order, in one gather.
        counts = np.array(samples_of_key, dtype=np.int64)
        key_start = np.cumsum(counts) - counts  # where each agent's rows start
        starts = key_start[np.searchsorted(keys, row_keys)]
        take = np.repeat(starts - np.cumsum(per_row) + per_row, per_row)
        take += np.arange(take.shape[0], dtype=np.int64)
        noise = [torch.cat(parts) if len(parts) > 1 else parts[0] for parts in (latents, components, gaussians)]
        if not (take.shape[0] == noise[0].shape[0] and bool(np.all(take[1:] > take[:-1]))):  # not the identity
            index = torch.from_numpy(take)
            noise = [part[index] for part in noise]
        latent_noise, component_noise, gaussian_noise = noise
        sample_row = torch.from_numpy(np.repeat(np.arange(batch.num_rows, dtype=np.int64), per_row))
        return (
            sample_row,
            latent_noise,
            component_noise.contiguous(),
            gaussian_noise.contiguous(),
        )

    @staticmethod
    def _split(
        requests: Sequence[Request],
        batch: GraphBatch,
        positions: np.ndarray,
        latent: np.ndarray,
        per_row: np.ndarray,
    ) -> list[ScenePrediction]:
        """Per-row outputs back to per-scene, per-agent, per-plan predictions. Each prediction's
        samples and latent are views of one array for the whole call (in world coordinates:
        one addition and one conversion for all rows, not one per row)."""
        starts = np.concatenate([[0], np.cumsum(per_row)]).tolist()
        origin = batch.origin.numpy()
        if bool(batch.heading.any()):  # from each row's heading frame back to the world's axes
            angle = np.repeat(batch.heading.numpy().astype(np.float64), per_row)[:, None]
            c, s_ = np.cos(angle), np.sin(angle)
            px, py = positions[..., 0], positions[..., 1]
            positions = np.stack((c * px - s_ * py, s_ * px + c * py), axis=-1)
        world = (positions + np.repeat(origin, per_row, axis=0)[:, None, :]).astype(np.float32, copy=False)
        latent = latent.astype(np.int64, copy=False)
        found: dict[int, list[tuple[int, int, AgentPrediction]]] = {s: [] for s in range(len(requests))}
        rows = zip(batch.row_scene.tolist(), batch.row_agent.tolist(), batch.row_plan.tolist(), strict=True)
        for row, (s, a, p) in enumerate(rows):
            agent = requests[s].scene.agents[a]
            lo, hi = starts[row], starts[row + 1]
            pred = AgentPrediction(agent.id, None if p < 0 else p, world[lo:hi], latent[lo:hi])
            found[s].append((a, p, pred))
        out = []
        for s, request in enumerate(requests):
            ids = [a.id for a in request.scene.agents]
            edges = [(ids[i], ids[j]) for i, j in batch.edges[s]]
            preds = [pred for _, _, pred in sorted(found[s], key=lambda t: (t[0], t[1]))]
            out.append(ScenePrediction(edges, preds))
        return out
