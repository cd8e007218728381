"""model.native: the C++ decoder loop gives the TorchScript decoder's answer, and is chosen well."""

from __future__ import annotations

import logging
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from model import native
from model.config import ModelConfig
from model.export import load, script
from model.graph import Agent, Scene, build_batch
from model.inference import Request, ScenePredictor
from model.network import NHumanModel, TypedLSTM
from service.settings import Settings
from tests.scenes import crowd, walker

ARTIFACT = Path(__file__).resolve().parent.parent / "model" / "artifacts" / "pedestrians.pt"
CFG = ModelConfig()
TWO_TYPES = ModelConfig(node_types=("PEDESTRIAN", "BIKE"))
needs_native = pytest.mark.skipif(not native.available(), reason=f"no native decoder: {native.unavailable_reason()}")
needs_bf16 = pytest.mark.skipif(not native.bfloat16_available(), reason="no native bfloat16 (AVX-512 BF16) here")
BOTH_PRECISIONS = pytest.mark.parametrize("bf16", [False, pytest.param(True, marks=needs_bf16)], ids=["f32", "bf16"])


def make_model(config: ModelConfig = CFG, seed: int = 0) -> NHumanModel:
    torch.manual_seed(seed)
    return NHumanModel(config).eval()


def both_decoders(scripted: bool) -> tuple[ScenePredictor, ScenePredictor]:
    """A two-type network (eager or TorchScript) with the TorchScript loop and with the C++ loop."""
    model = make_model(TWO_TYPES)
    network = script(model) if scripted else model
    reference = ScenePredictor(network, TWO_TYPES, decoder="torchscript")
    fast = ScenePredictor(network, TWO_TYPES, decoder="native")
    assert (reference.decoder, fast.decoder) == ("torchscript", "native")
    return reference, fast


def counted(predictor: ScenePredictor) -> list[int]:
    """Count the native decoder's calls (the samples of each) on this predictor."""
    calls: list[int] = []
    decode = predictor._native.decode_samples
    predictor._native.decode_samples = lambda *a, **k: calls.append(a[2].shape[0]) or decode(*a, **k)
    return calls


def assert_same_to_rounding(a, b, atol: float = 1e-5) -> None:
    assert a.edges == b.edges
    for x, y in zip(a.predictions, b.predictions, strict=True):
        assert (x.agent_id, x.plan_index) == (y.agent_id, y.plan_index)
        np.testing.assert_allclose(x.samples, y.samples, rtol=0, atol=atol)
        np.testing.assert_array_equal(x.latent, y.latent)


def test_where_a_compiler_is_the_native_decoder_builds() -> None:
    """The fast path must not vanish unnoticed where it could be had (CI has a compiler)."""
    compiler = os.environ.get("CXX", "c++")
    if shutil.which(compiler) is None:
        pytest.skip(f"no C++ compiler ({compiler}) here")
    assert native.available(), native.unavailable_reason()


@needs_native
@pytest.mark.parametrize("scripted", [False, True], ids=["eager", "torchscript"])
def test_native_gives_the_torchscript_decoders_answer(scripted) -> None:
    """Two node types, several plans, 1 to 23 samples (1 and 2-15 rows: the padded calls)."""
    reference, fast = both_decoders(scripted)
    calls = counted(fast)
    encodes: list[int] = []
    encode = fast._native._encode_rows  # (weights, inputs, starts=...)
    fast._native._encode_rows = lambda w, a, **k: encodes.append(a[0].shape[0]) or encode(w, a, **k)
    kinds = ("PEDESTRIAN", "BIKE")
    requests = [
        Request(crowd(9, kinds=kinds, plans=2), num_samples=23, seed=5),
        Request(crowd(4, kinds=kinds), num_samples=1, seed=6),
        Request(crowd(2), num_samples=3, seed=7),
        Request(ragged_scene(kinds), num_samples=17, seed=8),
    ]
    for request in requests:
        [a], [b] = reference.predict([request]), fast.predict([request])
        assert_same_to_rounding(a, b)
        assert sum(calls) == len(b.predictions) * request.num_samples  # every sample went through it
        assert encodes == [len(b.predictions)]  # and the C++ encoders
        calls.clear(), encodes.clear()


def ragged_scene(kinds: tuple[str, ...]) -> Scene:
    """Histories of 1, 3 and 8 points (left-padded masks), two types, and an agent alone."""
    base = crowd(6, kinds=kinds, seed=4)
    short = [
        walker("short1", (2.0, 2.0), (0.5, 0.1), steps=1, kind=kinds[-1]),
        walker("short3", (3.0, 1.0), (-0.2, 0.6), steps=3),
        Agent("alone", kinds[0], walker("x", (90.0, 90.0), (0.3, 0.3)).history),
    ]
    return Scene((*base.agents, *short), base.conditioning)


@needs_native
@pytest.mark.parametrize("scripted", [False, True], ids=["eager", "torchscript"])
@pytest.mark.parametrize(
    "config",
    [TWO_TYPES, ModelConfig(edge_combine="mean"), ModelConfig(edge_influence="sum"), ModelConfig(edge_influence="max")],
    ids=["bilstm-two-types", "mean", "sum", "max"],
)
def test_native_encoders_give_the_networks_encoding(scripted, config) -> None:
    """The history, edge and edge-influence LSTMs in C++ (model.native.NativeDecoder.encode)
    against the network's own `encode`, for each edge choice of the config, on short
    histories, several plans and an agent without edges."""
    model = make_model(config)
    network = script(model) if scripted else model
    fast = native.NativeDecoder(network)
    batch = build_batch([ragged_scene(config.node_types), crowd(5, kinds=config.node_types, plans=3)], config)
    assert not bool(batch.history_mask.all()) and not bool(batch.edge_mask.any(dim=1).all())  # both cases occur
    inputs = batch.network_inputs()
    with torch.inference_mode():
        expected = network.encode(*inputs)
        got = fast.encode(*inputs)
        expected_logits = network.prior_logits(expected, batch.row_type)
        logits = fast.prior_logits(*inputs)
    assert got.shape == expected.shape
    torch.testing.assert_close(got, expected, rtol=0, atol=2e-6)
    torch.testing.assert_close(logits, expected_logits, rtol=0, atol=1e-5)


@needs_native
def test_the_encoders_call_makes_the_decoders_start_and_draws_the_latent_as_the_network() -> None:
    """`encode_latent`'s per-type decoder start against the network's products, and its
    latent against the network's `sample_latent` on the same uniforms."""
    network = make_model(TWO_TYPES)
    fast = native.NativeDecoder(network)
    batch = build_batch([ragged_scene(TWO_TYPES.node_types), crowd(5, kinds=TWO_TYPES.node_types, plans=3)], TWO_TYPES)
    inputs = batch.network_inputs()
    torch.manual_seed(3)
    sample_row = torch.arange(batch.num_rows).repeat_interleave(7)
    noise = torch.rand(sample_row.shape[0])
    with torch.inference_mode():
        x, latent, start, starts = fast.encode_latent(*inputs, sample_row=sample_row, latent_noise=noise)
        _, want_latent, want_start = network.sample_latent(*inputs, sample_row, noise)
        w = fast._weights(decoder=True)
        spans = w.spans(batch.row_type)
        assert len(starts) == len(spans) == 2 and all(n > 0 for _, n in spans)
        for d, (first, n), (gx, hx) in zip(w.decoders, spans, starts, strict=True):
            rows = x[first : first + n]
            want_gx, want_hx = native.decoder_start_nodes(d.w_in, d.b_in, d.w_init, d.b_init, d.x_dim, rows)
            torch.testing.assert_close(gx, want_gx, rtol=0, atol=1e-5)
            torch.testing.assert_close(hx, want_hx, rtol=0, atol=1e-5)
    assert torch.equal(latent, want_latent) and torch.equal(start, want_start)


@needs_native
def test_the_encoders_call_refuses_inputs_that_do_not_fit() -> None:
    fast = native.NativeDecoder(make_model())
    batch = build_batch([crowd(3)], CFG)
    inputs = list(batch.network_inputs())
    w = fast._weights()
    args = [*inputs[:5], *inputs[6:], w.state_scale]
    with pytest.raises(RuntimeError, match="the node types' row counts must add up to the rows"):
        torch.ops.nhuman.encode_rows(*args, [batch.num_rows + 1], w.flags, w.encoder_alone)
    with pytest.raises(RuntimeError, match="24 weights per node type and 4 for the plan"):
        torch.ops.nhuman.encode_rows(*args, [batch.num_rows], w.flags, w.encoder_alone[:-1])
    with pytest.raises(RuntimeError, match="the inputs' sizes do not match"):
        torch.ops.nhuman.encode_rows(inputs[0][:, 1:], *args[1:], [batch.num_rows], w.flags, w.encoder_alone)
    with pytest.raises(RuntimeError, match="at least one node type"):
        torch.ops.nhuman.encode_rows(*args, [], [], w.encoder_alone[-4:])
    logits = torch.zeros(2, 2, 5)
    with pytest.raises(RuntimeError, match="draws for a row outside the logits"):
        torch.ops.nhuman.inverse_cdf_latent(logits, torch.tensor([0, 2]), torch.zeros(2), w.latent_digits)


@needs_native
@BOTH_PRECISIONS
def test_a_lone_agent_gets_the_same_answer_alone_or_batched_bit_for_bit(bf16) -> None:
    """One decoder row of a type (a lone agent's most likely future, or one sample), and a
    type with few rows for the prior: the native path pads every product to 16 columns or
    rows, so the batch company changes nothing, not even in the last bit."""
    precision = "bfloat16" if bf16 else "float32"
    predictor = load(ARTIFACT, precision=precision, decoder="native")
    lone = Scene((walker("solo", (1.0, 2.0), (0.4, 0.2)),))
    company = [crowd(6, seed=2), crowd(3, seed=5, plans=2)]
    for request in (Request(lone, most_likely=True), Request(lone, num_samples=1, seed=4)):
        others = [Request(s, most_likely=request.most_likely, num_samples=request.num_samples, seed=9) for s in company]
        [alone] = predictor.predict([request])
        batched = predictor.predict([*others, request])[-1]
        np.testing.assert_array_equal(alone.predictions[0].samples, batched.predictions[0].samples)
        np.testing.assert_array_equal(alone.predictions[0].latent, batched.predictions[0].latent)
    batch = build_batch([lone, *company], CFG)
    inputs = batch.network_inputs()
    with torch.inference_mode():
        together = predictor._native.prior_logits(*inputs)
        apart = predictor._native.prior_logits(*(t[:1] for t in inputs))
    assert torch.equal(together[:1], apart)


def test_auto_precision_is_float32_where_the_native_code_cannot_serve() -> None:
    """Auto means float32 with the TorchScript loop: its bfloat16 depends on the batch company.
    An artifact without decode_samples (older exports) is refused, naming the fix."""

    class Older(NHumanModel):
        def __getattribute__(self, name: str):
            if name == "decode_samples":
                raise AttributeError(name)
            return super().__getattribute__(name)

    with pytest.raises(ValueError, match=r"no decode_samples.*python -m training reexport"):
        ScenePredictor(Older(CFG).eval(), CFG, precision="auto")
    predictor = ScenePredictor(make_model(), CFG, precision="auto", decoder="torchscript")
    assert predictor.precision == "float32"


@needs_native
def test_the_masked_lstm_op_is_typed_lstm() -> None:
    """Random masks (not only left-padded ones), several groups, a row never observed."""
    torch.manual_seed(2)
    for groups, rows, steps, inputs, hidden in ((1, 10, 8, 4, 32), (3, 7, 5, 8, 8), (2, 1, 1, 3, 5)):
        lstm = TypedLSTM(groups, inputs, hidden)
        x, mask = torch.randn(groups, rows, steps, inputs), torch.rand(groups, rows, steps) > 0.4
        mask[0, 0] = False
        with torch.no_grad():
            h, c = lstm(x, mask)
            got = torch.ops.nhuman.masked_lstm(x, mask, lstm.weight_ih, lstm.weight_hh, lstm.bias, lstm.gate_scale)
        torch.testing.assert_close(got[0], h, rtol=0, atol=1e-6)
        torch.testing.assert_close(got[1], c, rtol=0, atol=1e-6)
        assert torch.equal(got[0][0, 0], torch.zeros(hidden))  # never observed: the zero state
    lstm = TypedLSTM(1, 4, 8)
    weights = (lstm.weight_ih.detach(), lstm.weight_hh.detach(), lstm.bias.detach(), lstm.gate_scale)
    with pytest.raises(RuntimeError, match=r"mask must be bool \(G, B, T\)"):
        torch.ops.nhuman.masked_lstm(torch.zeros(1, 2, 3, 4), torch.ones(1, 2, 3), *weights)
    with pytest.raises(RuntimeError, match=r"weight_ih must be \(G, In, 4H\)"):
        torch.ops.nhuman.masked_lstm(torch.zeros(1, 2, 3, 5), torch.ones(1, 2, 3, dtype=torch.bool), *weights)


@needs_native
@pytest.mark.parametrize("scripted", [False, True], ids=["eager", "torchscript"])
def test_native_most_likely_is_the_torchscript_most_likely(scripted) -> None:
    """The deterministic output: one row per agent and plan (1, 2-15: padded, and 16+ rows)."""
    reference, fast = both_decoders(scripted)
    calls: list[int] = []
    most_likely = fast._native.most_likely
    fast._native.most_likely = lambda *a, **k: calls.append(a[0].shape[0]) or most_likely(*a, **k)
    kinds = ("PEDESTRIAN", "BIKE")
    scenes = [crowd(9, kinds=kinds, plans=2), crowd(4, kinds=kinds), crowd(2), crowd(20, seed=2)]
    for scene in scenes:
        request = Request(scene, most_likely=True)
        [a], [b] = reference.predict([request]), fast.predict([request])
        assert_same_to_rounding(a, b)
    assert len(calls) == len(scenes)  # every call went through the C++ loop
    short = Request(crowd(9, kinds=kinds, plans=2, horizon=5), most_likely=True, horizon=5)
    [a], [b] = reference.predict([short]), fast.predict([short])
    assert b.predictions[0].samples.shape == (1, 5, 2)
    assert_same_to_rounding(a, b)


@needs_native
def test_native_gives_the_shipped_models_torchscript_answer() -> None:
    """The trained model (non-trivial weights, mixture picks that matter), 100 samples."""
    reference, fast = load(ARTIFACT, decoder="torchscript"), load(ARTIFACT, decoder="native")
    calls = counted(fast)
    request = Request(crowd(10, seed=3), num_samples=100, seed=11)
    [a], [b] = reference.predict([request]), fast.predict([request])
    assert sum(calls) == 10 * 100
    spread = max(float(np.ptp(x.samples[:, -1], axis=0).max()) for x in a.predictions)
    assert spread > 0.5  # the samples really differ from one another, so a wrong draw would show
    # A component is picked by comparing a CDF with uniform noise: a last-bit difference can
    # flip a pick that sits on the boundary. None did here; allow 1 sample in 1,000.
    far = [np.abs(x.samples - y.samples).max(axis=(1, 2)) > 1e-4 for x, y in zip(a.predictions, b.predictions)]
    assert np.concatenate(far).mean() <= 1e-3
    for x, y in zip(a.predictions, b.predictions, strict=True):
        np.testing.assert_array_equal(x.latent, y.latent)


@needs_native
@BOTH_PRECISIONS
def test_a_rows_answer_does_not_depend_on_how_many_rows_share_the_call(bf16) -> None:
    """decoder.cpp computes each row by the same operations wherever it sits (vector body or
    remainder), and MKL's products are column by column: bit for bit, any slice of 16 or more
    rows (the wrapper pads narrower calls, one row included, to 16: MKL's narrow paths round
    otherwise). The
    bfloat16 kernel pads every call to whole vectors of 16 rows itself: any slice at all."""
    torch.manual_seed(0)
    rows = 203
    gates = torch.randn(512, rows)
    h0 = torch.randn(128, rows) * 0.3
    a0 = torch.randn(2, rows) * 0.3
    w_rec, w_head, b_head = torch.randn(512, 130) * 0.1, torch.randn(96, 128) * 0.3, torch.randn(96, 1)
    uniform, normal = torch.rand(12, rows), torch.randn(12, 2, rows)

    def decode(sl: slice, mode: bool) -> torch.Tensor:
        state = (gates[:, sl], h0[:, sl], a0[:, sl])
        return torch.ops.nhuman.decode(
            *state, w_rec, w_head, b_head, uniform[:, sl], normal[:, :, sl], -5.0, 2.0, 3.0, mode, bf16
        )

    narrow = ((0, 1), (3, 5), (40, 55), (190, 203)) if bf16 else ()
    for mode in (False, True):
        whole = decode(slice(0, rows), mode)
        assert torch.isfinite(whole).all()
        for a, b in ((0, 16), (5, 21), (7, 40), (17, 33), (100, 203), (180, 200), (187, 203), *narrow):
            assert torch.equal(decode(slice(a, b), mode), whole[:, :, a:b]), (a, b, mode)


def _rows_case(rows: int, nodes: int = 7, latents: int = 25):
    """Random per-node and per-latent gate parts, and rows drawing on them."""
    torch.manual_seed(5)
    gates = (torch.randn(512, nodes), torch.randn(512, latents))
    state = (torch.randn(128, nodes) * 0.3, torch.randn(128, latents))
    index = (torch.randint(0, nodes, (rows,)), torch.randint(0, latents, (rows,)))
    a0 = torch.randn(2, rows) * 0.3
    weights = (torch.randn(512, 130) * 0.1, torch.randn(96, 128) * 0.3, torch.randn(96, 1))
    noise = (torch.rand(12, rows), torch.randn(12, 2, rows))
    return (*gates, *state), index, a0, weights, noise


@needs_native
@BOTH_PRECISIONS
def test_decode_rows_is_decode_on_the_gathered_gates_in_any_parts_and_threads(bf16) -> None:
    """`decode_rows` gathers each row's constant gates and initial state (x part + z part,
    as `_start`), then decodes its parts on its threads: whatever the parts and the threads,
    bit for bit the one-part answer, and that of `decode` given the gathered rows."""
    rows = 203
    (gx, gz, hx, hz), (node, latent), a0, weights, noise = _rows_case(rows)
    gates = gx.index_select(1, node) + gz.index_select(1, latent)
    h0 = hx.index_select(1, node) + hz.index_select(1, latent)
    for mode in (False, True):
        reference = torch.ops.nhuman.decode(gates, h0, a0, *weights, *noise, -5.0, 2.0, 3.0, mode, bf16)
        packed = torch.ops.nhuman.pack_decoder(*weights, bf16)  # as a loaded artifact's, once
        for parts, threads in ((1, 1), (2, 2), (3, 2), (7, 3), (203, 2)):
            for given in ([], packed):
                got = torch.ops.nhuman.decode_rows(
                    gx,
                    gz,
                    hx,
                    hz,
                    node,
                    latent,
                    a0,
                    *weights,
                    *noise,
                    -5.0,
                    2.0,
                    3.0,
                    mode,
                    bf16,
                    parts,
                    threads,
                    given,
                )
                assert torch.equal(got, reference), (mode, parts, threads, len(given))


def _decode_in_two_threads(case) -> torch.Tensor:
    (gx, gz, hx, hz), (node, latent), a0, weights, noise = case
    tail = (*weights, *noise, -5.0, 2.0, 3.0, False, False, 2, 2, [])
    return torch.ops.nhuman.decode_rows(gx, gz, hx, hz, node, latent, a0, *tail)


def _helpers() -> dict[int, tuple[int, set[int]]]:
    """The library's helper threads (Linux names them): tid -> (times it has been run on a
    CPU, the CPUs it may run on)."""
    out = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            if Path(f"/proc/self/task/{tid}/comm").read_text().strip() == "nhuman-decoder":
                stat = Path(f"/proc/self/task/{tid}/schedstat")
                runs = int(stat.read_text().split()[2]) if stat.exists() else 0
                out[int(tid)] = (runs, os.sched_getaffinity(int(tid)))
        except (FileNotFoundError, ProcessLookupError):  # a thread that has just ended
            pass
    return out


def _woken_helpers_cpus(case) -> list[set[int]]:
    """Decode in two threads -> the CPUs of each helper thread woken meanwhile (after a pause
    in which a helper woken late by an earlier call has finished)."""
    time.sleep(0.05)
    before = _helpers()
    _decode_in_two_threads(case)
    return [cpus for tid, (runs, cpus) in _helpers().items() if runs > before.get(tid, (0,))[0]]


@needs_native
@pytest.mark.skipif(
    not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2, reason="needs Linux and 2 CPUs"
)
@pytest.mark.skipif(not Path("/proc/self/schedstat").exists(), reason="no /proc/<pid>/schedstat here")
def test_the_decoders_helper_is_woken_off_the_callers_cpu() -> None:
    """A helper thread woken onto its caller's CPU waits there until the caller has decoded
    every part alone: so each is handed its task with the caller's CPU out of its affinity
    (and all of the caller's CPUs with the steering off). The answer stays the same."""
    case = _rows_case(256)
    reference = _decode_in_two_threads(case)
    allowed = os.sched_getaffinity(0)
    a, b = sorted(allowed)[:2]
    try:
        for cpu, other in ((a, b), (b, a), (a, b)):
            os.sched_setaffinity(0, {cpu})  # this thread only (Linux): the caller on one CPU
            assert torch.equal(_decode_in_two_threads(case), reference)
            woken = _woken_helpers_cpus(case)
            assert woken, "no helper thread named nhuman-decoder was woken"
            assert all(cpu not in h and other in h for h in woken), (cpu, woken)
        os.sched_setaffinity(0, allowed)
        assert torch.ops.nhuman.steer_helpers(False) is True
        assert torch.equal(_decode_in_two_threads(case), reference)
        woken = _woken_helpers_cpus(case)
        assert woken and all(h == allowed for h in woken), woken
    finally:
        torch.ops.nhuman.steer_helpers(True)
        os.sched_setaffinity(0, allowed)


@needs_native
def test_decode_rows_keeps_no_reference_to_its_inputs_once_it_returns() -> None:
    """A helper thread late to wake may hold the call's state after the call has returned:
    the inputs must not be in it (one made from a numpy array is freed under the GIL, which
    ends that thread, and the process, if Python is finalizing)."""
    (gx, gz, hx, hz), (node, latent), a0, weights, noise = _rows_case(256)
    inputs = (gx, gz, hx, hz, node, latent, a0, *weights, *noise)

    def references() -> list[int]:
        return [torch._C._storage_Use_Count(t.untyped_storage()._cdata) for t in inputs]

    before = references()
    for i in range(200):
        if i % 10 == 0:
            time.sleep(0.02)  # the helper sleeps: it may wake late for the next call
        tail = (*weights, *noise, -5.0, 2.0, 3.0, False, False, 2, 2, [])
        torch.ops.nhuman.decode_rows(gx, gz, hx, hz, node, latent, a0, *tail)
        assert references() == before, i


def _decode_in_a_child(queue) -> None:
    torch.set_num_threads(1)  # torch's own OpenMP threads hang in a forked child otherwise
    got = _decode_in_two_threads(_rows_case(256)).numpy()
    queue.put((got, len(_helpers()) if Path("/proc/self/task").exists() else None))


@needs_native
def test_a_forked_child_decodes_in_threads_of_its_own() -> None:
    """The parent's helper threads do not exist in a forked child: it makes its own (and
    does not hand its part to one of the parent's, which would leave the caller all of it)."""
    import multiprocessing

    reference = _decode_in_two_threads(_rows_case(256))  # the parent's helpers exist now
    context = multiprocessing.get_context("fork")
    queue = context.Queue()
    child = context.Process(target=_decode_in_a_child, args=(queue,))
    child.start()
    try:
        got, helpers = queue.get(timeout=60)
    finally:
        child.join(timeout=60)
        if child.is_alive():
            child.kill()
    assert child.exitcode == 0
    np.testing.assert_array_equal(got, reference.numpy())
    assert helpers is None or helpers >= 1, "the child decoded without a helper thread of its own"


@needs_native
def test_decode_rows_refuses_rows_outside_the_gates_and_no_parts() -> None:
    (gx, gz, hx, hz), (node, latent), a0, weights, noise = _rows_case(16)
    tail = (*weights, *noise, -5.0, 2.0, 3.0, False, False)
    with pytest.raises(RuntimeError, match="row 3 indexes outside the gates"):
        bad = node.clone()
        bad[3] = 7
        torch.ops.nhuman.decode_rows(gx, gz, hx, hz, bad, latent, a0, *tail, 1, 1, [])
    with pytest.raises(RuntimeError, match="rows and latent must be int64"):
        torch.ops.nhuman.decode_rows(gx, gz, hx, hz, node.int(), latent, a0, *tail, 1, 1, [])
    with pytest.raises(RuntimeError, match="parts and threads must be at least 1"):
        torch.ops.nhuman.decode_rows(gx, gz, hx, hz, node, latent, a0, *tail, 0, 1, [])
    packed = torch.ops.nhuman.pack_decoder(*weights, False)
    with pytest.raises(RuntimeError, match="packed weights for the other precision"):
        torch.ops.nhuman.decode_rows(gx, gz, hx, hz, node, latent, a0, *tail, 1, 1, packed[:4])
    with pytest.raises(RuntimeError, match="packed weight 2 does not fit this decoder"):
        misfit = [*packed[:2], packed[2][:, :-1].contiguous(), *packed[3:]]
        torch.ops.nhuman.decode_rows(gx, gz, hx, hz, node, latent, a0, *tail, 1, 1, misfit)
    ok = torch.ops.nhuman.decode_rows(gx, gz, hx, hz, node, latent, a0, *tail, 2, 2, packed)  # and it still works
    assert ok.shape == (12, 2, 16) and torch.isfinite(ok).all()
    none = torch.ops.nhuman.decode(
        gx[:, :0], hx[:, :0], a0[:, :0], *weights, noise[0][:, :0], noise[1][:, :, :0], -5.0, 2.0, 3.0, False
    )
    assert none.shape == (12, 2, 0)  # no rows: nothing to decode, no error


@needs_bf16
@pytest.mark.parametrize("hidden, components, rows", [(128, 16, 200), (6, 3, 5), (10, 1, 17)])
def test_the_bfloat16_kernel_computes_the_float32_products_to_bfloat16_rounding(hidden, components, rows) -> None:
    """Shapes off the kernel's blocks too (6M outputs not a multiple of 8, rows not of 16).
    One component far ahead of the others, so the mean is picked: the actions are smooth
    functions of the two products, and bfloat16 inputs (8 bits) keep them within 1%."""
    torch.manual_seed(3)
    m = components
    gates, h0, a0 = torch.randn(4 * hidden, rows), torch.randn(hidden, rows) * 0.5, torch.randn(2, rows) * 0.3
    w_rec, w_head = torch.randn(4 * hidden, hidden + 2) / hidden**0.5, torch.randn(6 * m, hidden) / hidden**0.5
    b_head = torch.zeros(6 * m, 1)
    b_head[0] = 20.0
    noise = (torch.rand(12, rows), torch.randn(12, 2, rows))
    f32, bf16 = (
        torch.ops.nhuman.decode(gates, h0, a0, w_rec, w_head, b_head, *noise, -5.0, 2.0, 100.0, True, b)
        for b in (False, True)
    )
    scale = f32.abs().max()
    assert scale > 0.1
    assert 0 < (bf16 - f32).abs().max() <= 0.01 * scale


@needs_native
@BOTH_PRECISIONS
def test_the_speed_cap_holds_and_mode_ignores_the_noise(bf16) -> None:
    torch.manual_seed(1)
    rows = 32
    args = (torch.randn(512, rows), torch.randn(128, rows), torch.zeros(2, rows))
    w_rec, w_head, b_head = torch.randn(512, 130) * 0.1, torch.randn(96, 128) * 3.0, torch.randn(96, 1) * 3.0
    uniform, normal = torch.rand(12, rows), torch.randn(12, 2, rows) * 10.0
    limit = 0.5
    sampled = torch.ops.nhuman.decode(*args, w_rec, w_head, b_head, uniform, normal, -5.0, 2.0, limit, False, bf16)
    speeds = sampled.pow(2).sum(dim=1).sqrt()
    assert speeds.max() <= limit * (1 + 1e-6) and speeds.max() > 0.9 * limit  # capped, and the cap bites
    weights = (w_rec, w_head, b_head)
    mode_a = torch.ops.nhuman.decode(*args, *weights, uniform, normal, -5.0, 2.0, limit, True, bf16)
    mode_b = torch.ops.nhuman.decode(*args, *weights, uniform * 0, normal * 0, -5.0, 2.0, limit, True, bf16)
    assert torch.equal(mode_a, mode_b)


@needs_native
def test_bad_inputs_to_the_op_are_refused_with_the_reason() -> None:
    rows = 16
    good = [torch.zeros(512, rows), torch.zeros(128, rows), torch.zeros(2, rows), torch.zeros(512, 130)]
    head = [torch.zeros(96, 128), torch.zeros(96, 1), torch.zeros(12, rows), torch.zeros(12, 2, rows)]
    with pytest.raises(RuntimeError, match=r"w_rec must be \(4H, H \+ 2\)"):
        torch.ops.nhuman.decode(*good[:3], torch.zeros(512, 129), *head, -5.0, 2.0, 3.0, False)
    with pytest.raises(RuntimeError, match="float32 CPU tensors only"):
        torch.ops.nhuman.decode(*good[:3], good[3].double(), *head, -5.0, 2.0, 3.0, False)
    with pytest.raises(RuntimeError, match="b_head must hold 6M values"):
        torch.ops.nhuman.decode(*good, head[0], torch.zeros(95, 1), *head[2:], -5.0, 2.0, 3.0, False)
    with pytest.raises(RuntimeError, match="normal 3-D"):
        torch.ops.nhuman.decode(*good, *head[:3], torch.zeros(12, 2 * rows), -5.0, 2.0, 3.0, False)
    with pytest.raises(RuntimeError, match=r"uniform must be \(S, R\)"):
        torch.ops.nhuman.decode(*good, *head[:2], torch.zeros(12, rows + 1), head[3], -5.0, 2.0, 3.0, False)
    odd = [torch.zeros(4 * 7, rows), torch.zeros(7, rows), torch.zeros(2, rows), torch.zeros(4 * 7, 9)]
    expected = "bfloat16 needs an even hidden size" if native.bfloat16_available() else "bfloat16 needs a CPU"
    with pytest.raises(RuntimeError, match=expected):
        torch.ops.nhuman.decode(*odd, torch.zeros(96, 7), *head[1:], -5.0, 2.0, 3.0, False, True)


@needs_native
def test_weights_changed_in_place_are_read_anew() -> None:
    """An eager network being trained: after an optimiser step, the native decoder answers
    with the new weights (it reads them on every call), also after a change through .data."""
    model = make_model()
    fast = ScenePredictor(model, CFG, decoder="native")
    reference = ScenePredictor(model, CFG, decoder="torchscript")
    request = Request(crowd(5), num_samples=20, seed=3)
    [before] = fast.predict([request])
    with torch.no_grad():
        for node_model in model.node_models.values():
            node_model.decoder_recurrent.weight.mul_(1.5)
            node_model.mixture_head.bias.add_(0.3)
    [after], [expected] = fast.predict([request]), reference.predict([request])
    assert not np.allclose(before.predictions[0].samples, after.predictions[0].samples, atol=1e-3)
    assert_same_to_rounding(expected, after)
    for node_model in model.node_models.values():  # through .data: no version counter bump
        node_model.mixture_head.bias.data.add_(0.5)
    [again], [expected] = fast.predict([request]), reference.predict([request])
    assert not np.allclose(after.predictions[0].samples, again.predictions[0].samples, atol=1e-3)
    assert_same_to_rounding(expected, again)


@needs_native
@BOTH_PRECISIONS
def test_a_loaded_artifacts_weights_read_once_give_the_same_answer_bit_for_bit(bf16) -> None:
    """load() reads (and packs) the weights once; read on every call, the answers are the same."""
    predictor = load(ARTIFACT, precision="bfloat16" if bf16 else "float32", decoder="native")
    frozen = predictor._native
    assert frozen._frozen is not None
    fresh = native.NativeDecoder(predictor.network, bfloat16=bf16)
    requests = [Request(crowd(7, plans=2), num_samples=9, seed=4), Request(crowd(3), most_likely=True)]
    for request in requests:
        predictor._native = frozen
        [a] = predictor.predict([request])
        predictor._native = fresh
        [b] = predictor.predict([request])
        for x, y in zip(a.predictions, b.predictions, strict=True):
            np.testing.assert_array_equal(x.samples, y.samples)
            np.testing.assert_array_equal(x.latent, y.latent)


@needs_native
def test_a_network_made_under_inference_mode_decodes_natively() -> None:
    """Weights made as inference tensors (no version counter, no autograd) are read right."""
    with torch.inference_mode():
        model = make_model()
        scripted = script(model)
    request = Request(crowd(5), num_samples=20, seed=3)
    for network in (model, scripted):
        [a] = ScenePredictor(network, CFG, decoder="torchscript").predict([request])
        [b] = ScenePredictor(network, CFG, decoder="native").predict([request])
        assert_same_to_rounding(a, b)


def test_decoder_choice_follows_the_setting_and_the_precision(monkeypatch, emulated_bfloat16) -> None:
    model = make_model()
    with pytest.raises(ValueError, match="decoder: 'fast' is not one of"):
        ScenePredictor(model, CFG, decoder="fast")
    predictor = ScenePredictor(model, CFG, decoder="torchscript")
    assert predictor.decoder == "torchscript"
    predictor = ScenePredictor(model, CFG, precision="bfloat16")  # auto: native where it runs bfloat16
    assert predictor.decoder == ("native" if native.bfloat16_available() else "torchscript")
    predictor.set_precision("float32")
    assert predictor.decoder == ("native" if native.available() else "torchscript")
    if native.available():
        assert not predictor._native.bfloat16
        pinned = ScenePredictor(model, CFG, decoder="native")
        if native.bfloat16_available():
            pinned.set_precision("bfloat16")
            assert (pinned.precision, pinned.decoder, pinned._native.bfloat16) == ("bfloat16", "native", True)
            pinned.set_precision("float32")
        monkeypatch.setattr(native, "bfloat16_available", lambda: False)  # a CPU without AVX-512 BF16
        with pytest.raises(RuntimeError, match="bfloat16 needs a CPU with AVX-512 BF16"):
            pinned.set_precision("bfloat16")
        assert (pinned.precision, pinned.decoder, pinned._native.bfloat16) == ("float32", "native", False)
        auto = ScenePredictor(model, CFG, precision="bfloat16")
        assert (auto.precision, auto.decoder) == ("bfloat16", "torchscript")  # auto falls back there
    assert Settings(decoder="native", precision="bfloat16").precision == "bfloat16"  # checked when loading


def test_auto_falls_back_to_torchscript_with_the_reason_logged(
    monkeypatch, caplog, tmp_path, emulated_bfloat16
) -> None:
    """No compiler: "auto" serves with the TorchScript decoder and says why; "native" fails."""
    monkeypatch.setattr(native, "_state", {})
    monkeypatch.setenv("NHUMAN_NATIVE_DIR", str(tmp_path))  # nothing built here
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    model = make_model()
    with caplog.at_level(logging.WARNING, logger="model.native"):
        predictor = ScenePredictor(model, CFG)
    assert predictor.decoder == "torchscript"
    assert "no C++ compiler" in caplog.text and "no-such-compiler" in caplog.text
    [out] = predictor.predict([Request(crowd(3), num_samples=4, seed=1)])
    assert out.predictions[0].samples.shape == (4, 12, 2)
    with pytest.raises(RuntimeError, match="native decoder: no C\\+\\+ compiler"):
        ScenePredictor(model, CFG, decoder="native")
    with pytest.raises(RuntimeError, match="no C\\+\\+ compiler"):
        predictor.set_decoder("native")
    assert predictor.decoder == "torchscript"  # the failed choice left the predictor as it was
    predictor.set_precision("bfloat16")
    assert (predictor.precision, predictor.decoder) == ("bfloat16", "torchscript")


def test_the_service_setting_reaches_the_model(artifact, monkeypatch) -> None:
    from service.predictor import Predictor

    def must_not_build() -> bool:
        raise AssertionError("decoder=torchscript must not build or load the C++ loop")

    with monkeypatch.context() as patch:
        patch.setattr(native, "available", must_not_build)
        predictor = Predictor(Settings(model=artifact, decoder="torchscript", warmup=False))
        predictor.load()
        assert predictor.ready, predictor.error
        assert predictor.model.decoder == "torchscript"

    wanted = ["torchscript", "auto"] + (["native"] if native.available() else [])
    for decoder in wanted:
        predictor = Predictor(Settings(model=artifact, decoder=decoder, warmup=False))
        predictor.load()
        assert predictor.ready, predictor.error
        expected = "native" if decoder == "native" or (decoder == "auto" and native.available()) else "torchscript"
        assert predictor.model.decoder == predictor.info()["decoder"] == expected


def test_the_library_is_found_or_built_where_it_can_be(monkeypatch, tmp_path) -> None:
    """NHUMAN_NATIVE_DIR wins; else the package's folder, or the user's cache where the
    package's folder cannot be written; a library already in either is used."""
    package, cache = tmp_path / "package", tmp_path / "cache"
    monkeypatch.setattr(native, "PACKAGE_DIR", package)
    monkeypatch.setenv("XDG_CACHE_HOME", str(cache))
    monkeypatch.delenv("NHUMAN_NATIVE_DIR", raising=False)
    assert native.library_path().parent == package
    monkeypatch.setattr(native, "_writable", lambda folder: folder != package)  # a read-only install
    target = native.library_path()
    assert target.parent == cache / "nhuman" / "native"
    target.parent.mkdir(parents=True)
    target.write_bytes(b"")  # built there before
    monkeypatch.setattr(native, "_writable", lambda folder: True)
    assert native.library_path() == target  # found, though the package's folder is writable now
    monkeypatch.setenv("NHUMAN_NATIVE_DIR", str(tmp_path / "mine"))
    assert native.library_path().parent == tmp_path / "mine"


@needs_native
def test_integrate_is_torchs_cumulative_sum_of_the_scaled_actions_bit_for_bit() -> None:
    torch.manual_seed(4)
    parts = [torch.randn(12, 2, 7) * 3, torch.randn(12, 2, 1), torch.randn(12, 2, 0)]
    got = torch.ops.nhuman.integrate(parts, 12, 1.7, 0.4)
    actions = torch.cat([p.permute(2, 0, 1) for p in parts]) * 1.7
    assert torch.equal(got, torch.cumsum(actions * 0.4, dim=1))
    assert torch.ops.nhuman.integrate([], 12, 1.0, 0.4).shape == (0, 12, 2)  # no rows: the horizon kept
    with pytest.raises(RuntimeError, match="a part's horizon is not steps"):
        torch.ops.nhuman.integrate([torch.zeros(12, 2, 3), torch.zeros(11, 2, 3)], 12, 1.0, 0.4)
    with pytest.raises(RuntimeError, match=r"each part must be float32 \(S, 2, m\)"):
        torch.ops.nhuman.integrate([torch.zeros(12, 3, 3)], 12, 1.0, 0.4)
