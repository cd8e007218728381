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
    # torch intra-op threads for the model (0: torch's default, one per core). One leaves the
    # other core to the event loop and avoids OpenMP's spin-wait on a shared machine.
    torch_threads: int = Field(1, ge=0)
    # Threads a model call's decoder samples are split between: 2 puts both cores on one scene.
    # Model calls running at once share them (decoder_threads // calls each), so under load a
    # call keeps to one thread (benchmarks/results/concurrency.md, decoder.md).
    decoder_threads: int = Field(2, ge=1, le=64)
    # The decoder's matmuls: float32, bfloat16, or auto: bfloat16 where the C++ decoder's own
    # bfloat16 kernel runs (AVX-512 BF16), else float32 (benchmarks/results/precision.md);
    # bfloat16 on a CPU that would emulate it is refused when the model loads.
    # Either way a scene's answer does not depend on its batch company. GET /model says which.
    precision: Literal["auto", "float32", "bfloat16"] = "auto"
    # Which code runs the encoders' LSTMs and the decoder's loop: native (C++, model/native/),
    # torchscript (the artifact's own code), or auto (native where it can be built and run the
    # precision, else torchscript with a warning). In float32 both give the same answer to float
    # rounding; GET /model says which one serves.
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
    # standard scenes. Every request of a batch waits for all of it, so a lower cap bounds the
    # worst wait, at some throughput (benchmarks/results/service.md).
    batch_max_rows: int = Field(4096, ge=1)
    # Longest a request waits for others to join its batch, in milliseconds.
    batch_max_wait_ms: float = Field(1.0, ge=0.0)
    # Model calls running at once, batching on or off. With 2, the next batch's Python part
    # (graph building, noise, encoders, holding the GIL) runs while the last one is in the C++
    # decoder, which does not hold it (benchmarks/results/service.md). 1: one call at a time.
    model_concurrency: int = Field(2, ge=1, le=16)
    # Requests waiting for the model before new ones get 503 / RESOURCE_EXHAUSTED.
    queue_max: int = Field(256, ge=1)
    # Longest a request may take in the server, in seconds (504 / DEADLINE_EXCEEDED).
    request_timeout_s: float = Field(10.0, gt=0.0)

    # Memory (glibc only; applied by `nhuman serve` at start) -------------------------
    # malloc arenas (0: glibc default, 8 per core). Fewer arenas keep less freed memory, but
    # the model's threads allocate on every step and would share locks with the event loop's.
    malloc_arena_max: int = Field(4, ge=0)
    # Allocations above this many bytes are mmapped and returned on free, so a large batch
    # does not leave its peak behind in the heap (0: glibc's default, dynamic threshold). Not
    # lower: every mmapped tensor costs its page faults on each use, and the decoder's per-step
    # tensors would be among them.
    malloc_mmap_threshold: int = Field(4 * 1024 * 1024, ge=0)
    # Free memory kept at the top of the heap rather than returned to the OS (0: glibc's
    # default). Fixing the mmap threshold pins this one at 128 KiB unless it is set too, and
    # then each model step gives its memory back and faults it in again.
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
