"""nhuman's prediction service: HTTP (FastAPI on uvicorn) and gRPC (grpc.aio), in one process
or in several workers on the same ports.

One core and thin adapters:

- `service.settings.Settings`: every port, path and limit (environment ``NHUMAN_*``).
- `service.predictor.Predictor`: loads the artifact once, validates a `Query`, predicts
  (directly, or through its dynamic `service.batching.Batcher`).
- `service.http_app.create_app` and `service.grpc_app.create_grpc_server`: one converter
  and one error mapping each, no logic.
- `service.server.Server`: both transports on one predictor, graceful shutdown;
  `service.cli.main` is ``nhuman serve``; `service.workers` runs one server per core.
- `service.errors`: the one exception tree.

Imports `model/` (graph building, artifact loading), never `training/`.
"""
