"""Every setting of the service in one pydantic-settings class (environment ``NHUMAN_*``).

``NHUMAN_HTTP_PORT=9000 nhuman serve`` and ``nhuman serve --http-port 9000`` are the
same; flags win over the environment. Nothing reads the environment at import time:
`Settings()` is built by the CLI (or a test) and passed down explicitly.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


def default_model_path() -> Path:
    """The shipped artifact, ``model/artifacts/pedestrians.pt``, wherever the package lies."""
    return Path(str(files("model") / "artifacts" / "pedestrians.pt"))


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="NHUMAN_", extra="forbid", frozen=True)

    # Network ---------------------------------------------------------------------
    # Address both servers listen on; a container sets 0.0.0.0.
    host: str = "127.0.0.1"
    # HTTP port (0: any free port).
    http_port: int = Field(8000, ge=0, le=65535)
    # gRPC port (0: any free port).
    grpc_port: int = Field(50051, ge=0, le=65535)

    # Model -----------------------------------------------------------------------
    # TorchScript artifact written by model.export.export.
    model: Path = Field(default_factory=default_model_path)
    # Expected sha256 of the model file (64 hex digits). Unset: the model card next to the
    # file (``<name>.md``, its ``| sha256 |`` row) says; a file that differs is never served.
    model_sha256: str | None = Field(None, pattern=r"^[0-9a-fA-F]{64}$")
    # Refuse a model file that nothing can verify (no card with a sha256 row, no model_sha256);
    # false: such a file (your own export) loads with a warning in the log.
    model_require_sha256: bool = False
    # Run a few predictions after loading, before reporting ready.
    warmup: bool = True
    # torch intra-op threads for the model (0: leave torch's default, one per core). One
    # thread leaves the other core to the event loop (parsing, encoding) and avoids the
    # OpenMP spin-wait collapse on a shared machine; scale out with processes instead.
    torch_threads: int = Field(1, ge=0)
    # Threads a model call's decoder samples are split between (each at torch_threads): 2 puts
    # both cores on one scene (a standard scene ~25% faster back to back), without the
    # spin-wait of 2 torch threads; calls with fewer than 64 samples per thread stay on one.
    # The model calls running at once share them: a call that starts while another runs
    # takes decoder_threads // calls (1 with the defaults), so under load each call keeps to
    # one thread and the split's extra CPU (1-10%) is not spent (benchmarks/results/concurrency.md).
    # On this VM the gain goes after 20 ms or more of idleness (the two threads then run at
    # half speed each: benchmarks/results/decoder.md); 1 serves sporadic requests as fast.
    decoder_threads: int = Field(2, ge=1, le=64)
    # The decoder's matmuls: float32, bfloat16, or auto: bfloat16 where the C++ decoder's own
    # bfloat16 kernel runs (AVX-512 BF16), else float32. That kernel takes ~25% off a standard
    # scene, with the same accuracy on held-out data (benchmarks/results/precision.md); a
    # sample moves by ~2 mm on average against float32. Either way a scene's answer does not
    # depend on its batch company (bit for bit with the native code). GET /model says which.
    precision: Literal["auto", "float32", "bfloat16"] = "auto"
    # Which code runs the decoder's loop (samples and most_likely): native (C++, model/native/: ~20% less
    # time per sample in float32; bfloat16 needs AVX-512 BF16), torchscript (the artifact's own code),
    # or auto (native where it can be built and run the precision, else torchscript, with a warning in
    # the log). In float32 both give the same answer to float rounding (~1e-6 m); GET /model says which
    # one serves.
    decoder: Literal["auto", "native", "torchscript"] = "auto"

    # Limits of one request -------------------------------------------------------
    # Agents per request, the conditioning agent included.
    max_agents: int = Field(256, ge=1)
    # Candidate plans of the conditioning agent.
    max_plans: int = Field(16, ge=1)
    # num_samples per agent and plan.
    max_samples: int = Field(1000, ge=1)
    # Default num_samples when the request gives none.
    default_samples: int = Field(20, ge=1)
    # Future steps a request may ask for.
    max_horizon: int = Field(100, ge=1)
    # Points per history (longer histories are fine up to this; the model reads its last points).
    max_history_points: int = Field(1000, ge=1)
    # Output size of one request: predicted agents x plans x samples x horizon.
    max_output_points: int = Field(2_000_000, ge=1)
    # HTTP request body in bytes (413 above it).
    max_body_bytes: int = Field(4 * 1024 * 1024, ge=1024)
    # gRPC message sizes in bytes.
    grpc_max_receive_bytes: int = Field(4 * 1024 * 1024, ge=1024)
    grpc_max_send_bytes: int = Field(64 * 1024 * 1024, ge=1024)
    # Concurrent gRPC RPCs (streams, health checks and reflection included) before RESOURCE_EXHAUSTED.
    grpc_max_concurrent_rpcs: int = Field(1024, ge=1)
    # Open StreamPredict streams before a new one gets RESOURCE_EXHAUSTED (a stream lives as long
    # as its robot; this keeps room for unary calls within grpc_max_concurrent_rpcs).
    grpc_max_streams: int = Field(256, ge=1)
    # Requests of one gRPC stream being predicted at once (the rest wait: backpressure).
    stream_max_in_flight: int = Field(8, ge=1)

    # Batching --------------------------------------------------------------------
    # Gather concurrent requests into one model call; false: one request per call.
    batching: bool = True
    # Most rows x samples (predicted agents x plans x num_samples) in one model call: 20
    # standard scenes (10 agents x 20 samples). A call over 8 standard scenes costs 2.9 ms a
    # scene and one over 32 2.5 ms, against 3.7 ms alone; at 32 clients a cap of 4096 served
    # 255-288 scenes/s where 1024 (5 scenes) served 168-214, with lower latency too: under
    # load every request waits in the queue anyway (benchmarks/results/service.md). Every
    # request of a batch waits for all of it, so a lower cap bounds the worst wait instead.
    batch_max_rows: int = Field(4096, ge=1)
    # Longest a request waits for others to join its batch, in milliseconds.
    batch_max_wait_ms: float = Field(1.0, ge=0.0)
    # Model calls running at once, batching on or off. With 2, the next batch is gathered,
    # and its Python part (graph building, noise, encoders: about 15% of a call, holding the
    # GIL) runs while the last one is in the C++ decoder (which does not hold it), so the two
    # cores stay busy: at 32 clients on the standard scene, with batching, HTTP served
    # 288-338 scenes/s against 277-306 with 1, gRPC 285-311 against 265-299; without batching
    # 169-187 against 163-176 and 156-169 against 146-165 (three runs of
    # benchmarks/service_bench.py). 1: one call at a time.
    model_concurrency: int = Field(2, ge=1, le=16)
    # Requests waiting for the model before new ones get 503 / RESOURCE_EXHAUSTED.
    queue_max: int = Field(256, ge=1)
    # Longest a request may take in the server, in seconds (504 / DEADLINE_EXCEEDED).
    request_timeout_s: float = Field(10.0, gt=0.0)

    # Memory (glibc only; applied by `nhuman serve` at start) -------------------------
    # malloc arenas (0: glibc default, 8 per core). Every arena keeps freed memory, but the
    # model thread and its decoder helpers allocate on every step: with 2 arenas they share
    # locks with the event loop's and gRPC's threads, and a standard scene took ~0.5 ms more
    # (same peak RSS with 2, 4 or the default: 331-332 MB under 32 clients).
    malloc_arena_max: int = Field(4, ge=0)
    # Allocations above this many bytes are mmapped and returned on free, so a large batch
    # does not leave its peak behind in the heap (0: glibc's default, dynamic threshold).
    # Not lower: every mmapped tensor costs its page faults on each use, and at 256 KiB the
    # decoder's per-step tensors of a standard scene (~400 KB) cost ~2,000 faults, ~2 ms, a scene.
    malloc_mmap_threshold: int = Field(4 * 1024 * 1024, ge=0)
    # Free memory kept at the top of the heap rather than returned to the OS (0: glibc's
    # default). Fixing the mmap threshold pins this one at 128 KiB unless it is set too, and
    # then each model step gives its memory back and faults it in again (~50% slower).
    malloc_trim_threshold: int = Field(64 * 1024 * 1024, ge=0)

    # Who may call (service/auth.py) ---------------------------------------------------
    # API keys, separated by commas or whitespace; with any key (here or in the file) /predict,
    # /model and the nhuman.v1.Predictor RPCs need "Authorization: Bearer <key>". Never logged.
    api_keys: SecretStr | None = None
    # A file of API keys, one per line ("#" starts a comment line); read at start.
    api_keys_file: Path | None = None
    # PEM certificate (chain) and private key: both set, HTTP and gRPC speak TLS only.
    tls_cert_file: Path | None = None
    tls_key_file: Path | None = None

    # Lifecycle -------------------------------------------------------------------
    # On SIGTERM: seconds in-flight requests get to finish before the process exits.
    shutdown_grace_s: float = Field(10.0, ge=0.0)

    @model_validator(mode="after")
    def _consistent(self) -> Settings:
        if self.default_samples > self.max_samples:
            raise ValueError(f"default_samples ({self.default_samples}) exceeds max_samples ({self.max_samples})")
        if (self.tls_cert_file is None) != (self.tls_key_file is None):
            raise ValueError("tls_cert_file and tls_key_file: set both (TLS) or neither")
        return self
