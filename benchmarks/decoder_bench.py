"""The decoder's cost on this CPU, and what its two shape rules buy: prints tables, writes results.

    python benchmarks/decoder_bench.py [--quick]

1. The floor: the decoder's matrix products for the standard scene (10 agents + a
   conditioning agent, 20 samples, horizon 12) in FLOPs, this CPU's float32 matmul
   throughput at those shapes, and so the time the products alone need on one and two
   cores, next to the measured decoder time.
2. Narrow calls: one sample per person, 2-15 rows, padded to 16 rows (the default) or not.
3. Parts: one call over 1-10 standard scenes, in parts of at most 256 samples (the
   default) or in one part per thread.
4. Idle gaps: the standard scene on one core and with the decoder in 2 threads (its helper
   steered off the caller's CPU, the default, and not), each call after 0, 2, 20, 50 or
   100 ms of sleep (a planner asking at 10 Hz leaves the machine idle).

Every A/B pair is timed interleaved in one process (this VM's speed drifts by tens of
percent within minutes). Writes benchmarks/results/<cpu family>/decoder.{json,md}. A seeded random
model of the paper's configuration: the weights do not change the time.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import machine  # noqa: E402  (benchmarks/, the script's folder)

from model import native  # noqa: E402
from model.config import ModelConfig  # noqa: E402
from model.export import script  # noqa: E402
from model.graph import build_batch  # noqa: E402
from model.inference import Request, ScenePredictor  # noqa: E402
from model.native import NativeDecoder  # noqa: E402
from model.network import NHumanModel  # noqa: E402
from model.synthetic import crowd  # noqa: E402

RESULTS = machine.results_dir()


def p50_ms(fn, runs: int) -> float:
    for _ in range(3):
        fn()
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3)


def interleaved(a, b, runs: int) -> tuple[float, float]:
    """p50 ms of a and of b, timed alternately (a, b, b, a, ...)."""
    for _ in range(3):
        a(), b()
    ta, tb = [], []
    for i in range(runs):
        for fn, out in ((a, ta), (b, tb)) if i % 2 == 0 else ((b, tb), (a, ta)):
            t = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t)
    return float(np.median(ta) * 1e3), float(np.median(tb) * 1e3)


def after_pauses(fns, runs: int, pause_s: float) -> list[float]:
    """p50 ms of each function, each call after a sleep of ``pause_s`` (not timed); the
    functions take turns call by call, in an order shuffled every round (seeded)."""
    order = np.random.default_rng(0)
    times: list[list[float]] = [[] for _ in fns]
    for r in range(3 + runs):
        for k in order.permutation(len(fns)):
            time.sleep(pause_s)
            t = time.perf_counter()
            fns[k]()
            if r >= 3:
                times[k].append(time.perf_counter() - t)
    return [float(np.median(t) * 1e3) for t in times]


def floor(predictor: ScenePredictor, config: ModelConfig, runs: int) -> dict:
    """FLOPs of the decoder's products, the CPU's matmul rate at their shapes, the decoder's time."""
    req = Request(crowd(10, seed=0), num_samples=20, seed=0)
    batch = build_batch([req.scene], config)
    per_row = np.full(batch.num_rows, 20, dtype=np.int64)
    noise = predictor._noise([req], batch, per_row, config.horizon)
    inputs = batch.network_inputs()
    sample_row, latent_noise, uniform, normal = noise
    rows, hid, steps = sample_row.shape[0], config.decoder_hidden, config.horizon
    net = predictor.network
    fast = NativeDecoder(net)
    with torch.inference_mode():
        x, latent, start = net.sample_latent(*inputs, sample_row, latent_noise)
        half = rows // 2
        whole_args = (x, inputs[5], sample_row, latent, start, uniform, normal)
        half_args = (x, inputs[5], sample_row[:half], latent[:half], start[:half], uniform[:half], normal[:half])
        decoder_ms, native_ms = interleaved(
            lambda: net.decode_samples(*whole_args), lambda: fast.decode_samples(*whole_args), runs
        )
        half_ms, native_half_ms = interleaved(
            lambda: net.decode_samples(*half_args), lambda: fast.decode_samples(*half_args), runs
        )
        encoder_ms, native_encoder_ms = interleaved(
            lambda: net.sample_latent(*inputs, sample_row, latent_noise),
            lambda: fast.sample_latent(*inputs, sample_row=sample_row, latent_noise=latent_noise),
            runs,
        )
        bf16 = {}
        if native.bfloat16_available():
            fast16 = NativeDecoder(net, bfloat16=True)
            _, bf16["whole"] = interleaved(
                lambda: fast.decode_samples(*whole_args), lambda: fast16.decode_samples(*whole_args), runs
            )
            _, bf16["half"] = interleaved(
                lambda: fast.decode_samples(*half_args), lambda: fast16.decode_samples(*half_args), runs
            )
    heads = 6 * config.mixture_components
    w_rec, w_head = torch.randn(4 * hid, hid + 2), torch.randn(heads, hid)
    a, h = torch.randn(hid + 2, rows), torch.randn(hid, rows)
    c, b = torch.randn(4 * hid, rows), torch.randn(heads, 1)
    rec_us = p50_ms(lambda: torch.addmm(c, w_rec, a), runs * 5) * 1e3
    head_us = p50_ms(lambda: torch.addmm(b, w_head, h), runs * 5) * 1e3
    flops_step = 2 * rows * (4 * hid * (hid + 2) + heads * hid)
    gflops = flops_step / ((rec_us + head_us) * 1e-6) / 1e9
    products_ms = steps * (rec_us + head_us) / 1e3
    return {
        "decoder_rows": rows,
        "flops_per_scene": flops_step * steps,
        "matmul_gflops_one_core": gflops,
        "products_ms_one_core": products_ms,
        "products_ms_two_cores": products_ms / 2,
        "decoder_ms_one_core": decoder_ms,
        "decoder_half_ms_one_core": half_ms,
        "native_decoder_ms_one_core": native_ms,
        "native_decoder_half_ms_one_core": native_half_ms,
        "encoder_ms_one_core": encoder_ms,
        "native_encoder_ms_one_core": native_encoder_ms,
        "native_bf16_decoder_ms_one_core": bf16.get("whole"),
        "native_bf16_decoder_half_ms_one_core": bf16.get("half"),
    }


def narrow(model: NHumanModel, config: ModelConfig, runs: int) -> list[dict]:
    """One sample per person (one decoder row each) padded to 16 rows or not, with the
    TorchScript loop (the network's min_decoder_rows, which the C++ loop follows too)."""
    padded = ScenePredictor(script(model), config, decoder="torchscript")
    plain_net = script(model)
    plain_net.min_decoder_rows = 1  # no padding
    plain = ScenePredictor(plain_net, config, decoder="torchscript")
    fast = ScenePredictor(script(model), config, decoder="native")
    fast_plain = ScenePredictor(plain_net, config, decoder="native")

    out = []
    for agents in (1, 2, 5, 10, 15, 20):
        req = Request(crowd(agents, seed=agents), num_samples=1, seed=agents)
        a, b = interleaved(lambda r=req: padded.predict([r]), lambda r=req: plain.predict([r]), runs)
        c, d = interleaved(lambda r=req: fast.predict([r]), lambda r=req: fast_plain.predict([r]), runs)
        out.append(
            {
                "agents": agents,
                "padded_ms": a,
                "unpadded_ms": b,
                "speedup": b / a,
                "native_padded_ms": c,
                "native_unpadded_ms": d,
                "native_speedup": d / c,
            }
        )
        print(
            f"1 sample, {agents:2d} agents: TorchScript loop padded {a:6.2f} ms, unpadded {b:6.2f} ms, "
            f"x{b / a:.2f}; C++ loop padded {c:6.2f} ms, unpadded {d:6.2f} ms, x{d / c:.2f}"
        )
    return out


def parts(model: NHumanModel, config: ModelConfig, runs: int) -> list[dict]:
    predictor = ScenePredictor(script(model), config, decoder_threads=2)
    default = native.MAX_PART_ROWS
    out = []
    for scenes in (1, 2, 5, 10):
        reqs = [Request(crowd(10, seed=s), num_samples=20, seed=s) for s in range(scenes)]

        def run(limit: int, reqs=reqs) -> None:
            native.MAX_PART_ROWS = limit
            predictor.predict(reqs)

        a, b = interleaved(lambda: run(default), lambda: run(10**9), max(10, runs // scenes))
        native.MAX_PART_ROWS = default
        samples = 200 * scenes
        out.append({"scenes": scenes, "samples": samples, "parts_ms": a, "one_part_per_thread_ms": b})
        print(
            f"{scenes:2d} scenes ({samples} samples), decoder in 2 threads: parts of <= {default}: {a / scenes:6.2f} "
            f"ms/scene, one part per thread: {b / scenes:6.2f} ms/scene, x{b / a:.2f}"
        )
    return out


def gaps(model: NHumanModel, config: ModelConfig, runs: int) -> list[dict]:
    one = ScenePredictor(script(model), config)
    split = ScenePredictor(script(model), config, decoder_threads=2)
    req = Request(crowd(10, seed=0), num_samples=20, seed=0)
    steering = native.available()

    def unsteered() -> None:  # the helper thread woken wherever the kernel puts it
        torch.ops.nhuman.steer_helpers(False)
        try:
            split.predict([req])
        finally:
            torch.ops.nhuman.steer_helpers(True)

    fns = [lambda: one.predict([req]), lambda: split.predict([req])] + ([unsteered] if steering else [])
    out = []
    for gap_ms in (0, 2, 20, 50, 100):
        got = after_pauses(fns, max(20, runs // 3), gap_ms / 1e3)
        row = {"gap_ms": gap_ms, "one_core_ms": got[0], "split_ms": got[1]}
        row["split_unsteered_ms"] = got[2] if steering else None
        out.append(row)
        more = f", helper not steered {got[2]:6.2f} ms" if steering else ""
        print(f"after {gap_ms:3d} ms idle: one core {got[0]:6.2f} ms, decoder in 2 threads {got[1]:6.2f} ms{more}")
    return out


def write_markdown(s: dict) -> None:
    f, m = s["floor"], s["machine"]

    def bf16(v: float | None) -> str:
        return "-" if v is None else f"{v:.2f}"

    lines = [
        "# Decoder benchmark (`benchmarks/decoder_bench.py`)",
        "",
        f"{machine.line(m)}, 1 torch thread. A seeded random model of the "
        "paper's configuration. A/B pairs are timed interleaved in one process.",
        "",
        "## The floor: the decoder's matrix products (standard scene)",
        "",
        f"The decoder runs {f['decoder_rows']} rows (10 agents x 20 samples) through 12 steps; per step a "
        "512x130 recurrent product and a 96x128 mixture head per row: "
        f"{f['flops_per_scene'] / 1e6:.0f} MFLOP per scene. At these shapes this CPU's float32 matmul "
        f"runs at {f['matmul_gflops_one_core']:.0f} GFLOP/s on one core.",
        "",
        "| | TorchScript code, ms | C++ (model/native/), float32, ms | C++, bfloat16 kernel, ms |",
        "|---|---:|---:|---:|",
        f"| the float32 products alone, one core | {f['products_ms_one_core']:.2f} | | |",
        f"| the float32 products alone, two cores | {f['products_ms_two_cores']:.2f} | | |",
        f"| the whole decoder, one core | {f['decoder_ms_one_core']:.2f} | {f['native_decoder_ms_one_core']:.2f} | "
        f"{bf16(f['native_bf16_decoder_ms_one_core'])} |",
        f"| half the samples, one core (what each of 2 decoder threads does) | {f['decoder_half_ms_one_core']:.2f} | "
        f"{f['native_decoder_half_ms_one_core']:.2f} | {bf16(f['native_bf16_decoder_half_ms_one_core'])} |",
        f"| encoders and latent draw (`sample_latent`), one core | {f['encoder_ms_one_core']:.2f} | "
        f"{f['native_encoder_ms_one_core']:.2f} | |",
        "",
        "In the TorchScript loop the rest of the decoder is the LSTM gates and the mixture sampling, "
        "about 30 small elementwise operations per step, each a separate pass over memory with its "
        "own dispatch. The C++ loop (the service's default, `decoder=auto`) takes, in float32, a "
        "few dozen rows at a time through the whole horizon with their state in cache: each step's gates "
        f"are dot products accumulated in vector registers ({', '.join(m['isa']) or 'SSE'} here) and put "
        "straight through the cell, which also adds the constant input and the previous action's part "
        "(so the recurrent product's depth is 128 rather than 130), and of the mixture head it computes "
        "only the 16 logits and the chosen component's 5 parameters (2 for `most_likely`), not all 96 "
        "outputs: fewer FLOPs than the products above. With `NHUMAN_PRECISION=bfloat16` (the service's "
        "`auto` on CPUs with AVX-512 BF16) the two products per step run in the library's own kernel on "
        "the BF16 dot-product instruction, bfloat16 weights and state with float32 sums "
        + (
            "(the bfloat16 column, A/B timed interleaved against the float32 one)."
            if f["native_bf16_decoder_ms_one_core"] is not None
            else "(not measured: this CPU has no bfloat16 arithmetic)."
        )
        + " The encoders, the prior and the latent's draw run row by row in C++ too, in one call.",
        "",
        "## Narrow calls padded to 16 rows (one sample per person)",
        "",
        "MKL's float32 matmul takes a slow path for 2 to 15 columns (a 512x130 by 130x10 product "
        "takes about 3x as long as by 130x16). The TorchScript loop's calls of 2 to 15 rows are therefore "
        "padded to 16. The C++ code pads one-row calls too, but only for the products before its loop "
        "(the decoder's start and the prior), where MKL's one-column path rounds otherwise than the wide "
        "one: the padding keeps a lone agent's answer bit-identical alone or batched. Its own loop "
        "computes each row alone at any width.",
        "",
        "| agents | TorchScript loop: padded ms | unpadded ms | speed-up | C++ loop: padded ms | unpadded ms "
        "| speed-up |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in s["narrow"]:
        lines.append(
            f"| {r['agents']} | {r['padded_ms']:.2f} | {r['unpadded_ms']:.2f} | x{r['speedup']:.2f} | "
            f"{r['native_padded_ms']:.2f} | {r['native_unpadded_ms']:.2f} | x{r['native_speedup']:.2f} |"
        )
    lines += [
        "",
        "## Decoder parts (several standard scenes in one call, decoder in 2 threads)",
        "",
        "A call's samples are decoded in parts of at most 256, taken by the 2 threads from a shared "
        "counter (the C++ loop, measured here, does it in one call per node type, on its own threads "
        "without the GIL; the TorchScript loop's parts are split in Python threads). One part per "
        "thread works on over 1 MB per step for large calls in the TorchScript loop, more than the L2 "
        "cache (the C++ float32 loop works on a few dozen rows at a time in any part); the speed-up "
        "column says what the parts buy the C++ loop. They also share the work evenly between the "
        "threads and bound the TorchScript loop's working memory, whatever the call's size.",
        "",
        "| scenes | samples | ms per scene, parts of <= 256 | ms per scene, one part per thread | speed-up |",
        "|---:|---:|---:|---:|---:|",
    ]
    for r in s["parts"]:
        n = r["scenes"]
        lines.append(
            f"| {n} | {r['samples']} | {r['parts_ms'] / n:.2f} | {r['one_part_per_thread_ms'] / n:.2f} | "
            f"x{r['one_part_per_thread_ms'] / r['parts_ms']:.2f} |"
        )
    lines += [
        "",
        "## Idle gaps (standard scene)",
        "",
        "Each call follows a sleep of the given length, not counted (a planner asking at 10 Hz "
        "leaves the machine idle between its requests); the three settings take turns call by call. "
        "The C++ loop's helper thread is woken with the caller's CPU taken out of its affinity (the "
        "default); the last column wakes it wherever the kernel puts it, which after a sleep can be "
        "the caller's own CPU, where it waits until the caller has decoded every part alone.",
        "",
        "| idle before each call | one core, ms | decoder in 2 threads, ms | the same, helper not steered, ms |",
        "|---:|---:|---:|---:|",
    ]
    for r in s["gaps"]:
        unsteered = "-" if r.get("split_unsteered_ms") is None else f"{r['split_unsteered_ms']:.2f}"
        lines.append(f"| {r['gap_ms']} ms | {r['one_core_ms']:.2f} | {r['split_ms']:.2f} | {unsteered} |")
    (RESULTS / "decoder.md").write_text("\n".join(lines) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="few runs, no results written (a smoke test)")
    args = parser.parse_args()
    runs = 10 if args.quick else 300
    torch.set_num_threads(1)
    torch.manual_seed(0)
    config = ModelConfig()
    model = NHumanModel(config).eval()
    f = floor(ScenePredictor(script(model), config, decoder="torchscript"), config, runs)
    print(json.dumps(f, indent=1))
    summary = {
        "machine": machine.describe(),
        "floor": f,
        "narrow": narrow(model, config, runs),
        "parts": parts(model, config, runs),
        "gaps": gaps(model, config, runs),
    }
    if not args.quick:
        RESULTS.mkdir(parents=True, exist_ok=True)
        (RESULTS / "decoder.json").write_text(json.dumps(summary, indent=1) + "\n")
        write_markdown(summary)


if __name__ == "__main__":
    main()
