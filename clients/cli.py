"""``nhuman predict SCENE.json [--grpc] [--plot OUT.png]``: send one snapshot, print a summary or draw it.

SCENE.json is a ``POST /predict`` body (see ``examples/*.json``). The summary names the
model, the graph, the server's timings and, for each predicted agent and plan, where
its sampled futures end and how far they spread; with a conditioning agent, the
closest any sample comes to each of its plans. ``--plot`` draws the histories, the
plans (dashed) and every sampled future coloured by its latent mode, to a PNG.
``--deadline-ms`` sets the request's server-side deadline. ``--stream N`` sends the scene
N times over one gRPC stream instead (``--rate`` Hz, ``--newest-first``), as a perception
loop would, and prints what came back: answered, superseded, errors, and the age of the
answers (from sending a snapshot to its answer).

`main` takes the words after the program name (``["predict", "scene.json", ...]``);
`predict_main` takes those after ``predict``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from clients.errors import NhumanError
from clients.grpc import DEFAULT_TARGET, GrpcClient
from clients.http import DEFAULT_URL, Client
from clients.types import Prediction, Snapshot

API_KEY_ENV = "NHUMAN_API_KEY"  # the client's key (the server's keys are NHUMAN_API_KEYS)


def add_predict_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("scene", type=Path, help="a POST /predict JSON body, e.g. examples/pedestrians.json")
    parser.add_argument("--grpc", action="store_true", help="send it over gRPC instead of HTTP")
    parser.add_argument("--url", default=DEFAULT_URL, help=f"HTTP base URL (default {DEFAULT_URL})")
    parser.add_argument("--target", default=DEFAULT_TARGET, help=f"gRPC host:port (default {DEFAULT_TARGET})")
    parser.add_argument("--plot", type=Path, metavar="OUT.png", help="draw the scene and its sampled futures")
    parser.add_argument("--plan", type=int, default=0, help="plan index to draw (default 0)")
    parser.add_argument("--samples", type=int, help="num_samples (overrides the scene's)")
    parser.add_argument("--seed", type=int, help="seed (overrides the scene's)")
    parser.add_argument("--timeout", type=float, default=10.0, help="seconds per call (default 10)")
    parser.add_argument(
        "--deadline-ms", type=int, help="the server answers DEADLINE_EXCEEDED / 504 past this, without predicting"
    )
    parser.add_argument("--stream", type=int, metavar="N", help="send the scene N times over one gRPC stream")
    parser.add_argument("--rate", type=float, metavar="HZ", help="with --stream: snapshots a second (default: no wait)")
    parser.add_argument(
        "--newest-first", action="store_true", help="with --stream: predict the newest waiting snapshot only"
    )
    parser.add_argument("--max-in-flight", type=int, help="with --stream: snapshots in the model at once")
    parser.add_argument(
        "--api-key",
        default=os.environ.get(API_KEY_ENV),
        help=f"API key for a server that requires one (default: ${API_KEY_ENV}, which keeps it out of `ps`)",
    )
    parser.add_argument("--tls", action="store_true", help="gRPC over TLS (HTTP: use an https:// --url)")
    parser.add_argument("--cacert", type=Path, metavar="PEM", help="CA certificate to trust for TLS (implies --tls)")
    return parser


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="nhuman", description="nhuman client commands")
    commands = parser.add_subparsers(dest="command", required=True)
    add_predict_arguments(commands.add_parser("predict", help="send a scene snapshot, print or plot the answer"))
    return parser


def load_scene(path: Path) -> Snapshot:
    try:
        return Snapshot.from_json(json.loads(path.read_text()))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SystemExit(f"nhuman predict: {path}: not a /predict JSON body ({type(exc).__name__}: {exc})") from None


def summary(snapshot: Snapshot, prediction: Prediction, *, plan_index: int | None = 0) -> str:
    """A few lines a person reads: the model, the graph, the timings, each agent's futures under one plan."""
    if snapshot.conditioning_agent is None:
        plan_index = None
    m, t = prediction.model, prediction.timing
    first = prediction.predictions[0]
    lines = [
        f"model {m.name} {m.version}: dt {m.dt:g} s, node types {', '.join(m.node_types)}",
        f"{len(snapshot.agents)} agents, {len(prediction.edges)} edges, "
        f"{len(prediction.predictions)} predictions of {first.samples.shape[0]} samples"
        f" x {first.samples.shape[1]} steps (seed {prediction.seed})",
        f"server: {t.total_ms:.1f} ms (model {t.model_ms:.1f} ms, queue {t.queue_ms:.1f} ms, batch of {t.batch_size})",
        "",
        "all agents, unconditioned:"
        if plan_index is None
        else f"under plan {plan_index} of {snapshot.conditioning_agent}:",
        f"{'agent':<12} {'mean end (x, y) m':>20}  {'spread m':>8}  {'modes':>5}",
    ]
    for p in prediction.for_plan(plan_index).values():
        ends = p.samples[:, -1, :]  # (S, 2)
        spread = float(np.sqrt(ends.var(axis=0).sum()))
        mean = ends.mean(axis=0)
        lines.append(
            f"{p.agent_id:<12} {f'({mean[0]:.2f}, {mean[1]:.2f})':>20}  {spread:8.2f}  {len(set(p.latent.tolist())):5d}"
        )
    if snapshot.conditioning_agent is not None:
        lines.append("")
        for k, plan in enumerate(snapshot.plans):
            samples = prediction.samples(k)  # (A, S, H, 2)
            gaps = np.linalg.norm(samples - plan[None, None, : samples.shape[2]], axis=-1)  # (A, S, H)
            lines.append(
                f"plan {k}: closest sampled approach to {snapshot.conditioning_agent} {gaps.min():.2f} m, "
                f"median over samples {np.median(gaps.min(axis=(0, 2))):.2f} m"
            )
    return "\n".join(lines)


def plot(snapshot: Snapshot, prediction: Prediction, out: Path, *, plan_index: int | None = 0) -> Path:
    """The scene and its sampled futures under one plan, coloured by latent mode, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    if snapshot.conditioning_agent is None:
        plan_index = None
    cmap = plt.get_cmap("turbo")
    modes = max(25, int(max(int(p.latent.max(initial=0)) for p in prediction.predictions)) + 1)
    # Frame the people and the bulk of their futures (a few far-flung samples may leave it).
    futures = [p.samples.reshape(-1, 2) for p in prediction.for_plan(plan_index).values()]
    known = np.concatenate([a.history for a in snapshot.agents] + list(snapshot.plans))
    spread = np.concatenate([known, *(np.percentile(f, [2, 98], axis=0) for f in futures)])
    low, high = spread.min(axis=0) - 1.0, spread.max(axis=0) + 1.0
    width, height = high - low
    fig, ax = plt.subplots(figsize=(9.0, float(np.clip(7.5 * height / width, 3.5, 9.0)) + 1.0), dpi=110)
    for p in prediction.for_plan(plan_index).values():
        for sample, z in zip(p.samples, p.latent):
            ax.plot(sample[:, 0], sample[:, 1], color=cmap(z / (modes - 1)), alpha=0.45, linewidth=0.9)
    for agent in snapshot.agents:
        robot = agent.id == snapshot.conditioning_agent
        ax.plot(agent.history[:, 0], agent.history[:, 1], color="crimson" if robot else "black", linewidth=2)
        ax.plot(*agent.history[-1], "o", color="crimson" if robot else "black", markersize=5)
        ax.annotate(agent.id, agent.history[-1], textcoords="offset points", xytext=(4, 4), fontsize=7)
    for k, plan in enumerate(snapshot.plans):
        chosen = k == plan_index
        ax.plot(plan[:, 0], plan[:, 1], "--", color="crimson", alpha=1.0 if chosen else 0.3, linewidth=1.5)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, modes - 1))
    fig.colorbar(sm, ax=ax, label="latent mode z", shrink=0.8)
    under = "" if plan_index is None else f", under plan {plan_index} of {snapshot.conditioning_agent} (dashed)"
    ax.set_title(f"{prediction.model.name} {prediction.model.version}: sampled futures{under}", fontsize=10)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_aspect("equal", adjustable="box")
    ax.grid(alpha=0.2)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def _percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def run_stream(args: argparse.Namespace, snapshot: Snapshot) -> int:
    """``--stream N``: the scene N times over one stream (paced at ``--rate``), and a summary."""
    sent: dict[str, float] = {}

    def ticks() -> Iterator[tuple[str, Snapshot]]:
        start = time.monotonic()
        for n in range(args.stream):
            if args.rate:
                time.sleep(max(0.0, start + n / args.rate - time.monotonic()))
            sent[f"tick-{n}"] = time.monotonic()
            yield f"tick-{n}", snapshot

    ages: list[float] = []
    superseded = 0
    errors: list[str] = []
    tls = {"api_key": args.api_key, "tls": args.tls, "root_certificates": args.cacert}
    options = {"newest_first": args.newest_first, "max_in_flight": args.max_in_flight, "deadline_ms": args.deadline_ms}
    started = time.monotonic()
    try:
        with GrpcClient(args.target, **tls) as client:
            for reply in client.stream(ticks(), **options):
                if reply.ok:
                    ages.append((time.monotonic() - sent[reply.request_id]) * 1000.0)
                elif reply.superseded:
                    superseded += 1
                else:
                    errors.append(f"{reply.request_id}: {reply.error}")
    except NhumanError as exc:
        print(f"nhuman predict: the stream failed: {exc.message}", file=sys.stderr)
        return 1
    took = time.monotonic() - started
    mode = "newest first" if args.newest_first else "in order"
    rate = f"{args.rate:g} Hz" if args.rate else "no wait"
    print(f"{args.stream} snapshots over one stream ({mode}, {rate}) in {took:.2f} s")
    print(f"answered {len(ages)} ({len(ages) / took:.1f}/s), superseded {superseded}, errors {len(errors)}")
    p50, p99 = _percentile(ages, 50), _percentile(ages, 99)
    print(f"age of the answers (sent to answered): p50 {p50:.1f} ms, p99 {p99:.1f} ms")
    for line in errors[:5]:
        print(f"  {line}", file=sys.stderr)
    return 1 if errors else 0


def run_predict(args: argparse.Namespace) -> int:
    snapshot = load_scene(args.scene)
    if args.samples is not None:
        snapshot = snapshot.replace(num_samples=args.samples)
    if args.seed is not None:
        snapshot = snapshot.replace(seed=args.seed)
    if args.stream is not None:
        return run_stream(args, snapshot)
    try:
        if args.grpc:
            tls = {"api_key": args.api_key, "tls": args.tls, "root_certificates": args.cacert}
            with GrpcClient(args.target, timeout=args.timeout, **tls) as grpc_client:
                prediction = grpc_client.predict(snapshot, deadline_ms=args.deadline_ms)
        else:
            with Client(args.url, timeout=args.timeout, api_key=args.api_key, root_certificates=args.cacert) as client:
                prediction = client.predict(snapshot, deadline_ms=args.deadline_ms)
    except NhumanError as exc:
        print(f"nhuman predict: {exc.message}", file=sys.stderr)
        return 1
    if snapshot.plans and not 0 <= args.plan < len(snapshot.plans):
        print(f"nhuman predict: --plan {args.plan}: the scene has {len(snapshot.plans)} plans", file=sys.stderr)
        return 2
    print(summary(snapshot, prediction, plan_index=args.plan))
    if args.plot is not None:
        print(f"wrote {plot(snapshot, prediction, args.plot, plan_index=args.plan)}")
    return 0


def predict_main(argv: Sequence[str] | None = None) -> int:
    """``nhuman predict`` with the words after ``predict``."""
    parser = add_predict_arguments(argparse.ArgumentParser(prog="nhuman predict", description=__doc__.split("\n")[0]))
    return run_predict(parser.parse_args(argv))


def main(argv: Sequence[str] | None = None) -> int:
    """The client command line, ``argv`` starting with the command (``predict ...``)."""
    return run_predict(_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
