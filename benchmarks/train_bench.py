"""Training throughput: the sampled-z training path against the exact enumeration over z.

    python benchmarks/train_bench.py [--data-eth DIR] [--data-nba DIR] [--steps 12] [--rounds 3]

Agent-windows (modeled rows) per second through a full optimiser step (batch assembly,
rotation for pedestrians, loss, backward, clipping, Adam), default configuration, on
ETH/UCY (eth split, its training scenes) and NBA batches of `batch_rows` rows:

- ``enumerate``: ``latent_samples=0``: E_q[log p(y|x,z)] summed over all 25 latent values,
  so the decoder is teacher-forced over B x 25 rows;
- ``sampled``: the default, ``latent_samples=1``: one z ~ q(z|x,y) per row (straight-through
  Gumbel-softmax), B rows through the decoder.

Each path on 1 and on 2 torch threads; the variants are timed in interleaved rounds (this
VM's speed drifts), each round a fresh model. bfloat16 autocast is measured only where the
CPU has bfloat16 arithmetic (avx512_bf16 or amx_bf16). The data default to the excerpts in
tests/data (so the script runs from a clean clone); point --data-eth / --data-nba at the
full datasets for the committed numbers. Writes benchmarks/results/<cpu family>/train.{json,md}.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import machine  # noqa: E402  (benchmarks/, the script's folder)

from model.graph import GraphBatch  # noqa: E402
from training import train as T  # noqa: E402
from training.config import TrainConfig  # noqa: E402

RESULTS = machine.results_dir()


def cpu_flags() -> set[str]:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def batches_for(cfg: TrainConfig, data: str, limit: int) -> tuple[list[GraphBatch], object]:
    model_cfg = T.default_model_config(cfg)
    snaps = T.training_snapshots(T.load_recordings(cfg, data, "train"), cfg, model_cfg)
    rng = np.random.default_rng(0)
    if len(snaps) > limit:
        snaps = [snaps[i] for i in sorted(rng.choice(len(snaps), limit, replace=False))]
    return T.precompute(snaps, model_cfg, cfg.conditioning_fraction, cfg.seed), model_cfg


def rows_per_second(
    cfg: TrainConfig, batches, model_cfg, steps: int, threads: int, bf16: bool, world: int = 1, rank: int = 0
) -> float:
    """Rows per second over ``steps`` optimiser steps after two warm-up steps (this process's rows)."""
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = T.NHumanModel(model_cfg)
    model.state_scale.copy_(T.state_scale_from(batches, model_cfg))
    model.train()
    loss_fn: torch.nn.Module = T._LossModule(model, cfg)
    if world > 1:
        loss_fn = torch.nn.parallel.DistributedDataParallel(loss_fn, find_unused_parameters=True)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
    groups = T.step_groups(batches, cfg.batch_rows, np.random.default_rng(1))
    while len(groups) < (steps + 2) * world:
        groups = groups + groups
    groups = groups[rank::world]
    gen = torch.Generator().manual_seed(2)

    def step(group: list[int]) -> int:
        batch = T.step_batch(batches, group, cfg, gen)
        with torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext():
            T.optimiser_step(loss_fn, model, opt, batch, 0.5, cfg.grad_clip)
        return batch.num_rows

    for g in groups[:2]:
        step(g)
    t = time.perf_counter()
    rows = sum(step(g) for g in groups[2 : steps + 2])
    return rows / (time.perf_counter() - t)


def _ddp_worker(rank: int, world: int, port: int, cfg: TrainConfig, data: str, limit: int, steps: int, queue) -> None:
    import os

    import torch.distributed as dist

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    batches, model_cfg = batches_for(cfg, data, limit)
    dist.barrier()
    queue.put(rows_per_second(cfg, batches, model_cfg, steps, 1, False, world, rank))
    dist.destroy_process_group()


def ddp_rows_per_second(cfg: TrainConfig, data: str, limit: int, steps: int, world: int = 2) -> float:
    """Rows per second of ``world`` processes of one thread each under DistributedDataParallel (gloo)."""
    import socket

    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = mp.get_context("spawn")
    queue = ctx.SimpleQueue()
    mp.spawn(_ddp_worker, args=(world, port, cfg, data, limit, steps, queue), nprocs=world, join=True)
    return sum(queue.get() for _ in range(world))


def shown_path(value: str) -> Path:
    """A data folder as the results file quotes it: inside the checkout relative to it, else
    DATA/<what follows its last "data" folder> (the datasets' folder differs by machine)."""
    path = Path(value).resolve()
    if path.is_relative_to(ROOT):
        return path.relative_to(ROOT)
    if "data" in path.parts:
        return Path("DATA", *path.parts[len(path.parts) - path.parts[::-1].index("data") :])
    return path


def command_line(args: argparse.Namespace) -> str:
    """The run's command, as the results file quotes it."""
    data = f"--data-eth {shown_path(args.data_eth)} --data-nba {shown_path(args.data_nba)}"
    counts = f"--steps {args.steps} --rounds {args.rounds} --snapshots {args.snapshots}"
    return f"python benchmarks/train_bench.py {data} {counts}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-eth", default=str(ROOT / "tests" / "data" / "eth_ucy"))
    parser.add_argument("--data-nba", default=str(ROOT / "tests" / "data" / "nba"))
    parser.add_argument("--steps", type=int, default=12, help="timed optimiser steps per measurement")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--snapshots", type=int, default=3000, help="training snapshots sampled per dataset")
    parser.add_argument("--out", default=str(RESULTS / "train"))
    args = parser.parse_args()

    flags = cpu_flags()
    has_bf16 = bool({"avx512_bf16", "amx_bf16"} & flags)
    datasets = {
        "ETH/UCY (eth split)": (TrainConfig(dataset="eth_ucy", split="eth"), args.data_eth),
        "NBA": (TrainConfig(dataset="nba", rotation_augmentation=False, frame_stride=5), args.data_nba),
    }
    variants = [
        ("enumerate", 0, 1, False),
        ("enumerate", 0, 2, False),
        ("sampled", 1, 1, False),
        ("sampled", 1, 2, False),
        ("sampled, DDP 2 processes", 1, 0, False),
    ]
    if has_bf16:
        variants.append(("sampled, bf16 autocast", 1, 2, True))
    rows: list[dict] = []
    for name, (base, data) in datasets.items():
        batches, model_cfg = batches_for(base, data, args.snapshots)
        rates: dict[str, list[float]] = {}
        for r in range(args.rounds):
            order = variants if r % 2 == 0 else variants[::-1]
            for label, samples, threads, bf16 in order:
                cfg = base.replace(latent_samples=samples)
                if threads == 0:  # DDP: two processes of one thread each
                    rate = ddp_rows_per_second(cfg, data, args.snapshots, args.steps)
                else:
                    rate = rows_per_second(cfg, batches, model_cfg, args.steps, threads, bf16)
                rates.setdefault(f"{label}|{threads}", []).append(rate)
                print(f"{name} round {r}: {label}, {threads or 2} thread(s): {rate:.0f} rows/s", flush=True)
        base_rate = float(np.median(rates["enumerate|1"]))
        for key, values in rates.items():
            label, threads = key.split("|")
            threads = threads if threads != "0" else "2"
            rows.append(
                {
                    "dataset": name,
                    "path": label,
                    "threads": int(threads),
                    "rows_per_s": [round(v, 1) for v in values],
                    "median_rows_per_s": round(float(np.median(values)), 1),
                    "speedup_vs_enumerate_1_thread": round(float(np.median(values)) / base_rate, 2),
                }
            )
    result = {
        "date": datetime.date.today().isoformat(),
        "cpu": T.cpu_name(),
        "cores": len(os.sched_getaffinity(0)),
        "bf16_hardware": has_bf16,
        "torch": torch.__version__,
        "data": {"eth_ucy": args.data_eth, "nba": args.data_nba},
        "batch_rows": TrainConfig().batch_rows,
        "steps_per_measurement": args.steps,
        "rounds": args.rounds,
        "rows": rows,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    lines = [
        "# Training throughput",
        "",
        f"`{command_line(args)}` on {result['cpu']} ({result['cores']} cores), torch {result['torch']}, "
        f"{result['date']}. Modeled rows (agent-windows) per second through a full optimiser step, "
        f"batches of about {result['batch_rows']} rows, median of {args.rounds} interleaved rounds of "
        f"{args.steps} steps. `enumerate` sums E_q[log p(y|x,z)] over all 25 latent values; `sampled` (the "
        "default) draws one z per row; DDP: two processes of one thread each (`torchrun --nproc_per_node 2`), "
        "their rows together. bfloat16 autocast: "
        + ("measured." if has_bf16 else "not measured, this CPU has no bfloat16 arithmetic."),
        "",
        "| data | path | threads | rows/s (median) | x enumerate, 1 thread |",
        "|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['dataset']} | {row['path']} | {row['threads']} | {row['median_rows_per_s']:.0f} | "
            f"x{row['speedup_vs_enumerate_1_thread']:.1f} |"
        )
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
