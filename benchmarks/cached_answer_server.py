"""``nhuman serve`` with the model call replaced by one cached answer: what the transport costs.

    python benchmarks/cached_answer_server.py serve [--set NAME=VALUE] [nhuman serve flags]

The first model call is real; every later one answers each of its requests with that first
answer, at once. Everything else (parsing, validation, batching, encoding, the sockets) is
the service's own, so a load generator against it measures the service's work per request
without the model's. `serving_bench.py` runs it; answers are the right shape, not the
requests' own: never a server for anything but a benchmark.
"""

from __future__ import annotations

import sys
import threading
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from service import predictor
from service.testing import main

_real_run = predictor.Predictor._run
_cached: list = []
_first = threading.Lock()  # model calls may run at once: only one makes the cached answer


def _cached_run(self: predictor.Predictor, jobs: list) -> list:
    with _first:
        if not _cached:
            _cached.extend(_real_run(self, jobs[:1]))
    return _cached * len(jobs)


# At import: the workers of `nhuman serve`, spawned, run this file's top level again, and so
# each replaces its own model call too.
predictor.Predictor._run = _cached_run  # type: ignore[method-assign]

if __name__ == "__main__":
    main()
