"""Prometheus metrics of one service instance (its own registry: no global state).

- ``nhuman_requests_total{transport, code}``: prediction requests by outcome; ``code`` is
  the HTTP status (``"200"``, ``"422"``...) or the gRPC status name (``"OK"``...).
- ``nhuman_request_seconds{transport}``: end-to-end latency inside the server.
- ``nhuman_batch_size``: requests per model call; ``nhuman_batch_rows``: rows x samples.
- ``nhuman_queue_depth``: requests waiting for the model.
- ``nhuman_in_flight``: requests accepted and not yet answered (waiting or in the model).
- ``nhuman_model_seconds``: duration of each model call (featurisation included).
- ``nhuman_ready``: 1 once the model is loaded and warmed up, 0 otherwise.
- ``nhuman_dropped_requests_total{reason}``: requests taken out of the queue before the model
  ran, because their caller gave up: ``deadline`` (timeout or gRPC deadline) or ``cancelled``
  (the client disconnected or cancelled the call).

Under several workers (`service.workers`) each worker's values go to files in one folder
(``PROMETHEUS_MULTIPROC_DIR``, set for the workers) and any worker's ``/metrics`` sums them all: counters and
histograms over every worker that ran, the queue and in-flight gauges over the live ones;
``nhuman_ready`` is the least of the live workers' (1 once all are ready).

A prediction request the client abandoned is counted in ``nhuman_requests_total`` with the
code ``499`` (HTTP, the client closed the connection) or ``CANCELLED`` (gRPC).
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest, multiprocess
from prometheus_client.exposition import CONTENT_TYPE_LATEST

_LATENCY_BUCKETS = (0.001, 0.002, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05, 0.075, 0.1, 0.2, 0.5, 1, 2, 5, 10)
_BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)
_ROW_BUCKETS = (20, 100, 200, 500, 1000, 2000, 5000, 10000, 50000, 200000)

CONTENT_TYPE = CONTENT_TYPE_LATEST


class Metrics:
    def __init__(self, multiprocess_dir: str | None = None) -> None:
        """``multiprocess_dir``: a worker's (`service.workers`): the folder of every worker's
        values, which ``exposition`` sums."""
        self._multiprocess_dir = multiprocess_dir
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter("nhuman_requests", "Prediction requests by outcome.", ["transport", "code"], registry=r)
        self.latency = Histogram(
            "nhuman_request_seconds",
            "Request latency in the server.",
            ["transport"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.batch_size = Histogram("nhuman_batch_size", "Requests per model call.", buckets=_BATCH_BUCKETS, registry=r)
        self.batch_rows = Histogram(
            "nhuman_batch_rows", "Rows x samples per model call.", buckets=_ROW_BUCKETS, registry=r
        )
        self.queue_depth = Gauge(
            "nhuman_queue_depth", "Requests waiting for the model.", registry=r, multiprocess_mode="livesum"
        )
        self.in_flight = Gauge(
            "nhuman_in_flight", "Requests accepted and not yet answered.", registry=r, multiprocess_mode="livesum"
        )
        self.model_seconds = Histogram(
            "nhuman_model_seconds", "Duration of one model call.", buckets=_LATENCY_BUCKETS, registry=r
        )
        self.ready = Gauge(
            "nhuman_ready", "1 when the model is loaded and warmed up.", registry=r, multiprocess_mode="livemin"
        )
        self.dropped = Counter(
            "nhuman_dropped_requests",
            "Requests dropped before the model ran because their caller gave up.",
            ["reason"],
            registry=r,
        )

    def observe_request(self, transport: str, code: str, seconds: float) -> None:
        self.requests.labels(transport, code).inc()
        self.latency.labels(transport).observe(seconds)

    def exposition(self) -> bytes:
        if self._multiprocess_dir is None:
            return generate_latest(self.registry)
        every_worker = CollectorRegistry()
        multiprocess.MultiProcessCollector(every_worker, path=self._multiprocess_dir)
        return generate_latest(every_worker)
