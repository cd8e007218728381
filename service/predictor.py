"""The one core of the service: load the artifact once, validate a query, predict.

HTTP and gRPC both turn their request into a `Query` (plain domain types), call
`Predictor.predict` and turn the `Prediction` back into their wire format; neither
holds any logic. A query is validated completely in `Predictor.prepare` BEFORE it
joins a batch, so one bad request can never fail a batch.

Lifecycle: ``await start()`` starts the batcher and loads the model in the worker
thread (``ready`` turns true once it is loaded and warmed up); ``begin_drain()``
refuses new work, ``await drain(grace)`` lets in-flight work finish, ``await stop()``
ends the batcher and the worker thread.
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.config import ModelConfig
from model.export import load
from model.graph import Agent, Conditioning, Scene, SceneError, validate_scene
from model.inference import Request, ScenePrediction, ScenePredictor
from service.batching import Batcher, BatchInfo
from service.errors import InvalidInput, NotReady, ShuttingDown
from service.integrity import verify_model_file
from service.metrics import Metrics
from service.settings import Settings

log = logging.getLogger(__name__)

MAX_SEED = 2**63 - 1
# Answers with more sample values than this are encoded in a thread, not on the event loop.
LARGE_ANSWER = 200_000
_SERVER_SEED_BITS = 53  # seeds the server draws fit a JSON number exactly (JavaScript clients)


def dt_range(dt: float) -> tuple[float, float]:
    """The ``dt`` values a request may give for a model of ``dt`` (inclusive; OpenAPI states the same)."""
    tolerance = 1e-6 * max(1.0, dt)
    return dt - tolerance, dt + tolerance


@dataclass(frozen=True)
class Query:
    """One prediction request as both transports hand it over (not yet validated)."""

    agents: Sequence[Agent]  # histories as (L, 2) float arrays, in metres
    dt: float | None = None  # seconds; None: the request left it out
    conditioning_agent: str | None = None  # id of the agent the plans belong to
    plans: Sequence[np.ndarray] = ()  # each (H, 2) future positions in metres
    horizon: int | None = None  # None: the model's
    num_samples: int | None = None  # None: settings.default_samples
    most_likely: bool = False
    seed: int | None = None  # None: the server draws one


@dataclass(frozen=True)
class Job:
    """A validated query, ready for the model."""

    request: Request  # seed always set
    horizon: int
    cost: int  # decoder rows (people x plans x samples): its share of a batch

    @property
    def key(self) -> tuple[int, bool]:
        """Requests of one model call must share horizon and output mode."""
        return (self.horizon, self.request.most_likely)


@dataclass(frozen=True)
class Timing:
    queue_ms: float  # waiting for a batch
    model_ms: float  # the model call
    batch_size: int  # requests in that call
    total_ms: float  # receipt to answer


@dataclass(frozen=True)
class Prediction:
    """The answer to one query."""

    scene: ScenePrediction  # edges and per-agent, per-plan samples
    seed: int
    horizon: int
    timing: Timing = field(default_factory=lambda: Timing(0.0, 0.0, 1, 0.0))

    @property
    def values(self) -> int:
        """Numbers in the answer's samples: adapters encode big answers off the event loop."""
        return sum(p.samples.size for p in self.scene.predictions)


def decoder_share(decoder_threads: int, calls: int) -> int:
    """Decoder threads for a model call that starts with ``calls`` calls running (itself
    included): an even share of ``decoder_threads``, at least 1, so that concurrent calls do
    not outnumber the cores; a lone call takes them all (lower latency). What it gains:
    benchmarks/results/*/concurrency.md."""
    return max(1, decoder_threads // max(1, calls))


class CallCount:
    """Model calls running now, for `decoder_share`: this process's, or, given ``shared`` (an
    array in shared memory with a slot per worker, each written by its own worker only), every
    worker's on the machine, so that the workers' decoders together do not outnumber the cores
    either. No lock is shared between processes: a worker killed at any moment holds none."""

    def __init__(self, shared: Any = None, slot: int = 0) -> None:
        self._shared, self._slot = shared, slot
        self._lock = threading.Lock()  # this process's threads
        self._mine = 0

    def enter(self) -> int:
        """Count a call in; -> the calls running now, itself included."""
        with self._lock:
            self._mine += 1
            if self._shared is None:
                return self._mine
            self._shared[self._slot] = self._mine
            return sum(self._shared)

    def leave(self) -> None:
        with self._lock:
            self._mine -= 1
            if self._shared is not None:
                self._shared[self._slot] = self._mine


def _warmup_requests(config: ModelConfig) -> list[Request]:
    """Small synthetic scenes: with a conditioning agent (both outputs) and without. Made here,
    not through `Predictor.prepare`: the request limits of the settings (a max_samples below
    20, say) must not keep the model from loading."""
    rng = np.random.default_rng(0)
    node_type, horizon = config.node_types[0], config.horizon
    agents = tuple(Agent(f"w{i}", node_type, rng.uniform(0.0, 4.0, (8, 2))) for i in range(4))
    plan = np.cumsum(np.full((horizon, 2), 0.3), axis=0) + agents[-1].history[-1]
    conditioned = Scene(agents, Conditioning("w3", plan[None]))
    return [
        Request(conditioned, num_samples=20, horizon=horizon, most_likely=False, seed=0),
        Request(conditioned, num_samples=20, horizon=horizon, most_likely=True, seed=0),
        Request(Scene(agents[:2]), num_samples=20, horizon=horizon, seed=0),
    ]


class Predictor:
    """Loads the artifact once and predicts scenes, batched across concurrent callers."""

    def __init__(
        self,
        settings: Settings,
        *,
        loader: Callable[[Path], ScenePredictor] | None = None,
        metrics: Metrics | None = None,
        before_ready: Callable[[], object] | None = None,
        calls: CallCount | None = None,
    ) -> None:
        """``before_ready``: called in the loading thread once the model is loaded and warmed
        up, before the predictor reports ready (`nhuman serve` freezes its heap there); if it
        raises, that is logged and the predictor is ready all the same. ``calls``: where the
        model calls running are counted (default: this predictor's own)."""
        self.settings = settings
        self.metrics = metrics or Metrics()
        self._loader = loader or self._load_artifact  # a seam: tests gate or fail loading
        self._before_ready = before_ready
        self._model: ScenePredictor | None = None
        self.calls = calls or CallCount()  # model calls running now (worker threads)
        self.state = "idle"  # idle -> loading -> ready | failed; ready -> draining
        self.error: str | None = None  # why loading failed
        self._executor: ThreadPoolExecutor | None = None
        self._batcher: Batcher[Job, ScenePrediction] | None = None
        self._load_task: asyncio.Future | None = None
        self.last_request = -float("inf")  # monotonic time the last prediction request came in

    # State ---------------------------------------------------------------------------

    @property
    def ready(self) -> bool:
        return self.state == "ready"

    @property
    def started(self) -> bool:
        return self._batcher is not None

    @property
    def model(self) -> ScenePredictor:
        if self._model is None:
            raise NotReady(self.status_message())
        return self._model

    def status_message(self) -> str:
        if self.state == "failed":
            return f"model failed to load: {self.error}"
        if self.state == "draining":
            return "server is shutting down"
        return "model is loading"

    def info(self) -> dict[str, Any]:
        """What GET /model and GetModel return."""
        meta = self.model.metadata
        return {
            "name": str(meta.get("name", "")),
            "version": str(meta.get("version", "")),
            "dt": float(meta.get("dt", self.model.config.dt)),
            "horizon": int(meta.get("horizon", self.model.config.horizon)),
            "history_length": int(meta.get("history_length", self.model.config.history_length)),
            "node_types": list(self.model.config.node_types),
            "edge_radius": float(meta.get("edge_radius", self.model.config.edge_radius)),
            "parameters": int(meta.get("parameters", 0)),
            "precision": self.model.precision,
            "decoder": self.model.decoder,
            "most_likely": self.model.config.most_likely_latent,
            "latent_sampling": self.model.latent_sampling,
            "frame": self.model.config.frame,
            "limits": self.limits(),
        }

    def limits(self) -> dict[str, int]:
        """What one request may ask for (settings; known before the model is loaded)."""
        s = self.settings
        return {
            "max_agents": s.max_agents,
            "max_plans": s.max_plans,
            "max_samples": s.max_samples,
            "max_horizon": s.max_horizon,
            "max_history_points": s.max_history_points,
            "max_output_points": s.max_output_points,
        }

    def model_ref(self) -> dict[str, Any]:
        """The ``model`` field of every response."""
        info = self.info()
        return {k: info[k] for k in ("name", "version", "dt", "horizon", "node_types")}

    # Lifecycle -----------------------------------------------------------------------

    def load(self) -> None:
        """Load and warm up the model (blocking); sets ``state`` to ready or failed."""
        self.state = "loading"
        started = time.monotonic()
        try:
            if self.settings.torch_threads:
                torch.set_num_threads(self.settings.torch_threads)
            self._verify(Path(self.settings.model))
            model = self._loader(Path(self.settings.model))
            model.set_precision(self.settings.precision)
            model.set_decoder(self.settings.decoder)
            model.set_decoder_threads(self.settings.decoder_threads)
            model.latent_sampling = self.settings.latent_sampling
            self._model = model
            if self.settings.warmup:
                self._warm_up(model)
        except Exception as exc:  # any failure leaves the service alive and not ready
            self._model = None
            self.error = str(exc)
            self.state = "failed"
            self.metrics.ready.set(0)
            log.error("model %s failed to load: %s", self.settings.model, exc)
            return
        if self._before_ready is not None:
            try:
                self._before_ready()
            except Exception:
                log.exception("the predictor's before-ready hook failed; serving all the same")
        if self.state == "loading":
            self.state = "ready"
            self.metrics.ready.set(1)
        meta = model.metadata
        log.info(
            "model %s %s loaded from %s in %.2f s (decoder loop: %s, precision: %s)",
            meta.get("name"),
            meta.get("version"),
            self.settings.model,
            time.monotonic() - started,
            model.decoder,
            model.precision,
        )

    def _load_artifact(self, path: Path) -> ScenePredictor:
        """The artifact with the settings' decoder and precision from the start (so that
        decoder=torchscript never builds the C++ loop)."""
        return load(path, precision=self.settings.precision, decoder=self.settings.decoder)

    def _verify(self, path: Path) -> None:
        """The file's sha256 against the configured value or its model card (IntegrityError if not)."""
        s = self.settings
        checked = verify_model_file(path, s.model_sha256, required=s.model_require_sha256)
        if checked.source is None:
            log.warning(
                "model file %s is NOT verified (sha256 %s): no model card with a sha256 row next to it and no "
                "NHUMAN_MODEL_SHA256; set NHUMAN_MODEL_SHA256=%s to pin it",
                path,
                checked.digest,
                checked.digest,
            )
        else:
            log.info("model file %s verified: sha256 %s matches %s", path, checked.digest, checked.source)

    def _warm_up(self, model: ScenePredictor) -> None:
        """TorchScript optimises a graph on its first runs: run them before going ready."""
        for request in _warmup_requests(model.config):
            for _ in range(3):
                model.predict([request])

    async def start(self) -> bool:
        """Start the batcher and load the model in the background; False if already started."""
        if self.started:
            return False
        s = self.settings
        self._executor = ThreadPoolExecutor(max_workers=s.model_concurrency, thread_name_prefix="nhuman-model")
        self._batcher = Batcher(
            self._run,
            self._executor,
            max_rows=s.batch_max_rows,
            max_wait_s=s.batch_max_wait_ms / 1000.0,
            max_queue=s.queue_max,
            enabled=s.batching,
            metrics=self.metrics,
            concurrency=s.model_concurrency,
        )
        self._batcher.start()
        if self._model is None and self.state in ("idle", "failed"):
            self.state = "loading"
            self._load_task = asyncio.get_running_loop().run_in_executor(self._executor, self.load)
        return True

    async def wait_loaded(self, timeout: float | None = None) -> bool:
        """Wait for the background load; True if the model is ready."""
        if self._load_task is not None:
            async with asyncio.timeout(timeout):
                await asyncio.shield(self._load_task)
        return self.ready

    def begin_drain(self) -> None:
        """Refuse new work from now on (readiness turns false); in-flight work continues."""
        if self.state in ("ready", "loading"):
            self.state = "draining"
        self.metrics.ready.set(0)
        if self._batcher is not None:
            self._batcher.close_intake()

    async def drain(self, timeout: float | None) -> bool:
        """Wait for queued and running work; False if ``timeout`` seconds passed first."""
        if self._batcher is None:
            return True
        return await self._batcher.wait_idle(timeout)

    async def stop(self) -> None:
        self.begin_drain()
        if self._batcher is not None:
            await self._batcher.stop()
            self._batcher = None
        if self._load_task is not None:
            await asyncio.gather(self._load_task, return_exceptions=True)
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None

    # Validation ----------------------------------------------------------------------

    def prepare(self, query: Query) -> Job:
        """Validate ``query`` completely; raises InvalidInput naming the field, or NotReady."""
        if self.state == "draining":
            raise ShuttingDown("server is shutting down")
        return self._prepare(query, self.model)

    def _prepare(self, query: Query, model: ScenePredictor) -> Job:
        s = self.settings
        config = model.config
        if len(query.agents) > s.max_agents:
            raise InvalidInput("agents", f"at most {s.max_agents} agents per request, got {len(query.agents)}")
        if query.dt is None:
            raise InvalidInput("dt", "Field required")
        low, high = dt_range(config.dt)
        if not low <= query.dt <= high:
            raise InvalidInput("dt", f"must equal the model's dt of {config.dt} s, got {query.dt}")
        horizon = config.horizon if query.horizon is None else query.horizon
        if not 1 <= horizon <= s.max_horizon:
            given = "" if query.horizon is not None else " (the model's horizon, for a request that gives none)"
            raise InvalidInput("horizon", f"must be between 1 and {s.max_horizon}, got {horizon}{given}")
        num_samples = s.default_samples if query.num_samples is None else query.num_samples
        if not 1 <= num_samples <= s.max_samples:
            raise InvalidInput("num_samples", f"must be between 1 and {s.max_samples}, got {num_samples}")
        if query.seed is not None and not 0 <= query.seed <= MAX_SEED:
            raise InvalidInput("seed", f"must be between 0 and {MAX_SEED}, got {query.seed}")
        for i, agent in enumerate(query.agents):
            if not agent.id:
                raise InvalidInput(f"agents[{i}].id", "must not be empty")
            if len(agent.history) > s.max_history_points:
                raise InvalidInput(
                    f"agents[{i}].history", f"at most {s.max_history_points} points, got {len(agent.history)}"
                )
        conditioning = None
        n_plans = 1
        if query.conditioning_agent is not None:
            plans = list(query.plans)
            if len(plans) > s.max_plans:
                raise InvalidInput("conditioning.plans", f"at most {s.max_plans} plans, got {len(plans)}")
            for p, plan in enumerate(plans):
                if len(plan) != horizon:
                    raise InvalidInput(
                        f"conditioning.plans[{p}]", f"must hold exactly horizon={horizon} positions, got {len(plan)}"
                    )
            stacked = np.stack(plans).astype(np.float64) if plans else np.zeros((0, horizon, 2))
            conditioning = Conditioning(query.conditioning_agent, stacked)
            n_plans = max(1, len(plans))
        scene = Scene(tuple(query.agents), conditioning)
        try:
            validate_scene(scene, config, horizon)
        except SceneError as exc:
            raise InvalidInput(exc.field, exc.reason) from None
        modeled = len(query.agents) - (1 if conditioning is not None else 0)
        per_row = 1 if query.most_likely else num_samples
        points = modeled * n_plans * per_row * horizon
        if points > s.max_output_points:
            raise InvalidInput(
                "num_samples",
                f"the answer would hold {points} positions (agents x plans x samples x horizon), "
                f"more than the limit of {s.max_output_points}",
            )
        seed = secrets.randbits(_SERVER_SEED_BITS) if query.seed is None else query.seed
        request = Request(scene, num_samples=num_samples, horizon=horizon, most_likely=query.most_likely, seed=seed)
        decoder_rows = config.most_likely_rows if query.most_likely else num_samples
        return Job(request, horizon, modeled * n_plans * decoder_rows)

    # Prediction ----------------------------------------------------------------------

    def _run(self, jobs: list[Job]) -> list[ScenePrediction]:
        """One model call for jobs sharing a key (runs in the worker thread); `_prepare` has
        validated each scene with this model, which is never replaced once loaded.

        The model calls running at once share ``decoder_threads``: a call that starts while
        another runs splits its decoder samples between ``decoder_threads // calls`` threads
        (1 with the defaults), so that under load the decoders do not outnumber the threads
        (`decoder_share`; under several workers, the calls of all of them); a call alone takes
        them all."""
        calls = self.calls.enter()
        try:
            threads = decoder_share(self.settings.decoder_threads, calls)
            return self.model.predict([job.request for job in jobs], validated=True, decoder_threads=threads)
        finally:
            self.calls.leave()

    def predict_now(self, query: Query) -> Prediction:
        """Validate and predict in the calling thread, without batching (tests, tools)."""
        started = time.monotonic()
        job = self._prepare(query, self.model)
        (scene,) = self._run([job])
        took = (time.monotonic() - started) * 1000.0
        return Prediction(scene, int(job.request.seed), job.horizon, Timing(0.0, took, 1, took))

    async def predict(
        self,
        query: Query,
        *,
        timeout: float | None = None,
        received: float | None = None,
        job: Job | None = None,
        eager: bool = False,
    ) -> Prediction:
        """Validate, then predict through the batcher; ``timeout`` in seconds (from ``received``)
        caps the wait. ``job``: ``query`` as `prepare` gave it already (not validated again).
        ``eager``: the batch does not wait for companions (`Batcher.submit`)."""
        self.last_request = time.monotonic()
        received = self.last_request if received is None else received
        if self._batcher is None:
            raise NotReady("predictor is not started")
        job = self.prepare(query) if job is None else job
        limit = self.settings.request_timeout_s if timeout is None else min(timeout, self.settings.request_timeout_s)
        left = limit - (time.monotonic() - received)
        self.metrics.in_flight.inc()
        try:
            scene, info = await self._batcher.submit(job, key=job.key, cost=job.cost, timeout=left, eager=eager)
        finally:
            self.metrics.in_flight.dec()
        return Prediction(scene, int(job.request.seed), job.horizon, _timing(info, received))


def _timing(info: BatchInfo, received: float) -> Timing:
    return Timing(
        queue_ms=info.queue_s * 1000.0,
        model_ms=info.model_s * 1000.0,
        batch_size=info.size,
        total_ms=(time.monotonic() - received) * 1000.0,
    )
