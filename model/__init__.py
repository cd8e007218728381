"""nhuman's model package: pure torch + numpy, imports nothing from the rest.

- `model.config.ModelConfig`: every model choice (frozen dataclass).
- `model.graph`: snapshot domain types (`Agent`, `Conditioning`, `Scene`), `build_batch`
  (the one featurisation), `GraphBatch`, `SceneError`.
- `model.network.NHumanModel`: the CVAE-LSTM graph network.
- `model.inference`: `ScenePredictor`, `Request`, `ScenePrediction`, `AgentPrediction`.
- `model.export`: `export` / `load` (TorchScript artifact), checkpoints as plain dicts.
"""
