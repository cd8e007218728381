"""nhuman's training package: loaders, training loop, evaluation. Imports `model/`, never the reverse.

- `training.data`: ETH/UCY and NBA loaders to scene snapshots (`Recording`, `Snapshot`).
- `training.config.TrainConfig`: every training choice (frozen dataclass).
- `training.train.train`: Adam, KL annealing, clipping, checkpoints, early stopping, DDP.
- `training.metrics`: ADE/FDE and the constant-velocity and linear baselines.
- `training.evaluate`: the ETH/UCY leave-one-scene-out protocol, results to JSON and Markdown.
- `python -m training {train,evaluate,export}`: the command line (`training.cli`).
"""
