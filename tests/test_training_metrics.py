"""Metrics on hand-computed cases, the baselines, and the evaluation protocol on the excerpt."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from model.config import ModelConfig
from training import data as D
from training import metrics as M
from training.evaluate import (
    evaluate_split,
    evaluation_snapshots,
    markdown_table,
    model_errors,
    with_most_likely_latent,
)

ETH = Path(__file__).parent / "data" / "eth_ucy"
DATA_NBA = Path(__file__).parent / "data" / "nba"


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    """The machine is shared: one intra-op thread, as training uses by default."""


def test_ade_and_fde_on_a_hand_computed_case():
    truth = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    samples = np.array(
        [
            [[1.0, 0.0], [2.0, 0.0], [3.0, 4.0]],  # errors 0, 0, 4 -> ADE 4/3, FDE 4
            [[1.0, 3.0], [2.0, 3.0], [3.0, 0.0]],  # errors 3, 3, 0 -> ADE 2, FDE 0
        ]
    )
    ade, fde = M.displacement_errors(samples, truth)
    np.testing.assert_allclose(ade, [4 / 3, 2.0])
    np.testing.assert_allclose(fde, [4.0, 0.0])
    # best of N takes each minimum separately
    assert M.best_of_n(samples, truth) == pytest.approx((4 / 3, 0.0))


def test_constant_velocity_extrapolates_the_last_step():
    history = np.array([[0.0, 0.0], [5.0, 5.0], [6.0, 5.5]])
    np.testing.assert_allclose(M.constant_velocity(history, 3), [[7.0, 6.0], [8.0, 6.5], [9.0, 7.0]])
    np.testing.assert_allclose(M.constant_velocity(history[:1], 2), [[0.0, 0.0], [0.0, 0.0]])


def test_linear_fit_is_exact_on_a_line_and_least_squares_otherwise():
    t = np.arange(8, dtype=float)
    line = np.stack([0.5 * t, 2.0 - 0.25 * t], axis=1)
    np.testing.assert_allclose(M.linear_fit(line, 2), [[4.0, 0.0], [4.5, -0.25]], atol=1e-12)
    # x = 0, 0, 3 at t = -2, -1, 0: the least-squares line is x = 2.5 + 1.5 t, so 4.0 at t = 1
    zig = np.array([[0.0, 0.0], [0.0, 0.0], [3.0, 0.0]])
    np.testing.assert_allclose(M.linear_fit(zig, 1), [[4.0, 0.0]], atol=1e-12)


def test_evaluation_uses_only_agents_with_the_full_window():
    cfg = ModelConfig()
    snaps = evaluation_snapshots(D.load_eth_ucy(ETH, "eth", "test"), cfg)
    assert snaps
    for snap in snaps:
        for agent, future in zip(snap.scene.agents, snap.future, strict=True):
            if np.isfinite(future).all():
                assert len(agent.history) >= 8
    # every visible agent stays in the scene as a neighbour
    assert any(not np.isfinite(s.future).all() for s in snaps)


def test_a_perfectly_linear_walker_has_zero_baseline_error():
    pos = np.full((25, 1, 2), np.nan)
    pos[:, 0, 0] = np.arange(25) * 0.4
    pos[:, 0, 1] = 1.0
    rec = D.Recording("line", pos, ("PEDESTRIAN",), ("a",), 0.4)
    from training.evaluate import baseline_errors

    result = baseline_errors(evaluation_snapshots([rec], ModelConfig()), ModelConfig())
    assert result["constant_velocity"]["count"] == 25 - 7 - 12
    assert result["constant_velocity"]["ade"] == pytest.approx(0.0, abs=1e-9)
    assert result["linear"]["fde"] == pytest.approx(0.0, abs=1e-9)


def test_model_errors_and_table_on_the_excerpt(tmp_path):
    import torch

    from model.export import checkpoint_dict
    from model.network import NHumanModel
    from training.train import save_checkpoint

    tiny = ModelConfig(decoder_hidden=16, mixture_components=2, history_hidden=8, latent_mlp_hidden=8)
    torch.manual_seed(0)
    net = NHumanModel(tiny)
    snaps = evaluation_snapshots(D.load_eth_ucy(ETH, "eth", "test"), tiny)[:6]
    errors = model_errors(net, snaps, samples=20, seed=0)
    assert errors["count"] == sum(int(np.isfinite(s.future).all(axis=(1, 2)).sum()) for s in snaps)
    assert errors["ade_best_of_20"] <= errors["ade_most_likely"] + 10.0
    assert np.isfinite(errors["nll"])
    # the paper's most-likely row beside the default one: the same weights, argmax z
    paper = model_errors(with_most_likely_latent(net, "argmax"), snaps, samples=20, seed=0)
    assert "ade_most_likely_argmax" not in paper
    assert errors["ade_most_likely_argmax"] == pytest.approx(paper["ade_most_likely"], abs=1e-9)
    assert errors["fde_most_likely_argmax"] == pytest.approx(paper["fde_most_likely"], abs=1e-9)
    assert errors["ade_best_of_20"] == pytest.approx(paper["ade_best_of_20"], abs=1e-9)  # samples unchanged
    assert errors["ade_most_likely"] != pytest.approx(paper["ade_most_likely"], abs=1e-6)
    # the paper's sampling of z beside the default stratified one: the same weights and seeds
    assert errors["ade_best_of_20_independent"] != pytest.approx(errors["ade_best_of_20"], abs=1e-9)
    # best of 20 is never worse than best of 1 with the same first sample seed
    one = model_errors(net, snaps, samples=1, seed=0)
    assert errors["ade_best_of_20"] <= one["ade_best_of_1"] + 1e-9

    save_checkpoint(tmp_path / "best.pt", net, torch.optim.Adam(net.parameters()), train_config={}, epoch=1)
    result = evaluate_split(ETH, "eth", tmp_path / "best.pt")
    assert result["model"]["count"] == result["baselines"]["linear"]["count"] > 0
    table = markdown_table({"eth": result})
    assert "| **nhuman (ours: z stratified over p(z\\|x))** |" in table
    assert "Trajectron++ (leak fixed) | 0.67 / 1.18" in table
    assert "| nhuman, z drawn independently (the paper's sampling) |" in table
    assert "| nhuman most likely, argmax z (the paper's) |" in table
    assert checkpoint_dict  # the checkpoint helper is the model's


def test_evaluate_runs_keeps_the_scores_of_splits_without_a_run(tmp_path):
    import json

    from model.network import NHumanModel
    from training.evaluate import evaluate_runs
    from training.train import save_checkpoint

    tiny = ModelConfig(decoder_hidden=16, mixture_components=2, history_hidden=8, latent_mlp_hidden=8)
    out = tmp_path / "results"
    out.mkdir()
    runs = tmp_path / "runs"
    (runs / "eth").mkdir(parents=True)
    net = NHumanModel(tiny)
    save_checkpoint(runs / "eth" / "best.pt", net, torch.optim.Adam(net.parameters()), train_config={}, epoch=1)
    scored = evaluate_split(ETH, "eth", runs / "eth" / "best.pt")
    kept = json.loads(json.dumps({**scored, "split": "hotel", "model": {**scored["model"], "ade_best_of_20": 0.123}}))
    (out / "eth_ucy.json").write_text(json.dumps({"hotel": kept}))
    results = evaluate_runs(ETH, runs, ["eth", "hotel"], out)
    assert results["hotel"] == kept  # no run: the committed entry stays
    assert results["eth"]["model"]["count"] > 0  # scored afresh from its run
    assert set(json.loads((out / "eth_ucy.json").read_text())) == {"eth", "hotel"}
    # A split left out of the splits asked for keeps its entry too.
    assert evaluate_runs(ETH, runs, ["eth"], out)["hotel"] == kept
    assert list(json.loads((out / "eth_ucy.json").read_text())) == ["eth", "hotel"]


def test_shipped_artifacts_are_rescored_and_their_cards_follow(tmp_path):
    """`evaluate --artifacts` scores exported models (keeping each split's training record);
    `reexport --results` puts the new numbers in each artifact and its card."""
    import json

    from model.export import export, load
    from model.network import NHumanModel
    from training.cli import main

    tiny = ModelConfig(decoder_hidden=16, mixture_components=2, history_hidden=8, latent_mlp_hidden=8)
    arts, out = tmp_path / "artifacts", tmp_path / "results"
    arts.mkdir()
    out.mkdir()
    export(NHumanModel(tiny), arts / "eth.pt", name="t", version="1", extra={"evaluated_on": "eth", "metrics": {}})
    (arts / "eth.md").write_text(
        "# t\n\n| sha256 | `x` |\n| size | 1 bytes |\n\n## Metrics (m)\n\n| metric | value |\n"
        "|---|---|\n| ade_best_of_20 | 9.000 |\n\nA note after the table.\n"
    )
    record = {"epoch": 7, "checkpoint": "final/eth/best.pt"}
    (out / "eth_ucy.json").write_text(json.dumps({"eth": {"split": "eth", "training": record}}))
    cmd = ["evaluate", "--data", str(ETH), "--artifacts", str(arts), "--splits", "eth", "--out", str(out)]
    assert main(cmd) == 0
    scored = json.loads((out / "eth_ucy.json").read_text())["eth"]
    assert scored["training"] == record and scored["model"]["count"] > 0
    assert main(["reexport", str(arts / "eth.pt"), "--results", str(out / "eth_ucy.json")]) == 0
    metrics = load(arts / "eth.pt").metadata["extra"]["metrics"]
    assert metrics["ade_best_of_20"] == scored["model"]["ade_best_of_20"]
    assert metrics["constant_velocity_ade"] == scored["baselines"]["constant_velocity"]["ade"]
    card = (arts / "eth.md").read_text()
    assert f"| ade_best_of_20 | {scored['model']['ade_best_of_20']:.3f} |" in card and "9.000" not in card
    assert card.startswith("# t\n") and "## Metrics (m)" in card and card.endswith("|\n\nA note after the table.\n")
    assert main([*cmd, "--dataset", "nba"]) == 2  # NBA scores its run, not an artifact folder
    (out / "other.json").write_text(json.dumps({"hotel": scored}))
    assert main(["reexport", str(arts / "eth.pt"), "--results", str(out / "other.json")]) == 2  # no entry for eth


def test_export_with_results_writes_a_model_card_with_the_sha256(tmp_path):
    import hashlib
    import json

    from model.export import load
    from model.network import NHumanModel
    from training.cli import main
    from training.train import save_checkpoint

    tiny = ModelConfig(decoder_hidden=16, mixture_components=2, history_hidden=8, latent_mlp_hidden=8)
    net = NHumanModel(tiny)
    cfg = {"dataset": "eth_ucy", "split": "eth"}
    save_checkpoint(
        tmp_path / "best.pt", net, torch.optim.Adam(net.parameters()), train_config=cfg, epoch=1, wall_s=3.0
    )
    results = {"eth": {"split": "eth", "model": {"ade_best_of_20": 0.5, "count": 3}, "baselines": {}}}
    (tmp_path / "r.json").write_text(json.dumps(results))
    args = ["export", "--checkpoint", str(tmp_path / "best.pt"), "--out", str(tmp_path / "p.pt")]
    assert main([*args, "--results", str(tmp_path / "r.json"), "--result-key", "eth", "--command-line", "cmd"]) == 0
    card = (tmp_path / "p.md").read_text()
    assert hashlib.sha256((tmp_path / "p.pt").read_bytes()).hexdigest() in card
    assert "| ade_best_of_20 | 0.500 |" in card and "eth/test/*.txt" in card
    assert load(tmp_path / "p.pt").metadata["extra"]["metrics"]["ade_best_of_20"] == 0.5


def test_render_writes_a_png_of_sampled_futures(tmp_path):
    from model.network import NHumanModel
    from training.render import render_from_data
    from training.train import save_checkpoint

    tiny = ModelConfig(decoder_hidden=16, mixture_components=2, history_hidden=8, latent_mlp_hidden=8)
    net = NHumanModel(tiny)
    save_checkpoint(tmp_path / "best.pt", net, torch.optim.Adam(net.parameters()), train_config={}, epoch=1)
    snap = render_from_data(tmp_path / "best.pt", ETH, tmp_path / "fig.png", samples=5)
    assert (tmp_path / "fig.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert snap.source == "eth/test/biwi_eth.txt"


def test_ablation_variants_cover_the_papers_tables_and_tabulate():
    from training.ablate import VARIANTS, markdown
    from training.config import TrainConfig

    groups = {g for g, _, _ in VARIANTS.values()}
    assert groups == {"Table I", "Table II", "edge combination", "edge influence"}
    radii = sorted(c.get("edge_radius", 3.0) for g, c, _ in VARIANTS.values() if g == "Table II")
    assert radii == [1.0, 2.0, 3.0, 4.0, 5.0]
    for _, changes, _ in VARIANTS.values():
        ModelConfig(**changes)  # every variant is a valid config
    fake = {"v": {"group": "Table I", "paper_val_nll": -19.0, "runs": {"0": {"best_val_nll": -3.0, "epochs": 2}}}}
    assert "| Table I | v | -3.00 | 1 | 2 |  | 0 |  | -19.00 | – |" in markdown(fake, 2.0, TrainConfig(max_steps=5))


def test_ablation_table_says_whether_the_papers_order_holds_beyond_the_seeds_spread():
    from training.ablate import markdown
    from training.config import TrainConfig

    def entry(paper: float, *nll: float) -> dict:
        runs = {str(i): {"best_val_nll": v, "epochs": 1} for i, v in enumerate(nll)}
        return {"group": "g", "paper_val_nll": paper, "runs": runs}

    results = {
        "base (default)": entry(-20.0, -40.0, -41.0, -39.0),
        "worse in the paper, worse here": entry(-10.0, -30.0, -31.0, -29.0),
        "worse in the paper, better here": entry(-10.0, -50.0, -51.0, -49.0),
        "better in the paper, tied here": entry(-30.0, -40.5, -39.5, -40.2),
    }
    table = markdown(results, 5.0, TrainConfig(max_steps=0, patience=4))
    assert "-40.00 +- 1.00 | 3 |" in table
    assert "| worse in the paper, worse here |" in table and table.count("| holds |") == 1
    assert table.count("| reversed |") == 1 and table.count("| within noise |") == 1
    assert "4 epochs of patience" in table


def test_nba_evaluation_on_the_validation_excerpt_writes_json_and_markdown(tmp_path):
    from model.network import NHumanModel
    from training.evaluate import evaluate_nba
    from training.train import save_checkpoint

    types = D.nba_node_types()
    tiny = ModelConfig(node_types=types, dt=0.2, horizon=15, decoder_hidden=16, mixture_components=2)
    net = NHumanModel(tiny)
    train_cfg = {"dataset": "nba", "nba_types": "team_role"}
    save_checkpoint(tmp_path / "best.pt", net, torch.optim.Adam(net.parameters()), train_config=train_cfg, epoch=1)
    other = tmp_path / "mirrored" / "best.pt"
    other.parent.mkdir()
    mirrored = {**train_cfg, "mirror_augmentation": True}
    save_checkpoint(other, NHumanModel(tiny), torch.optim.Adam(net.parameters()), train_config=mirrored, epoch=1)
    result = evaluate_nba(DATA_NBA, tmp_path / "best.pt", tmp_path, samples=20, stride=20, compare=[other])
    # one usable example of 144 steps: frames 7 .. 128 have the full 8 + 15 window; every 20th from 0
    assert result["model"]["count"] == 10 * len([t for t in range(0, 144, 20) if 7 <= t <= 128])
    assert (tmp_path / "nba.json").is_file()
    table = (tmp_path / "nba.md").read_text()
    assert "constant velocity" in table and "typed as his team's forward" in table
    assert result["model_all_forwards"]["count"] == result["model"]["count"]
    # A compared run: scored on the same agents, its own rows in the table.
    assert result["compared"]["mirrored"]["model"]["count"] == result["model"]["count"]
    assert "run `mirrored` (with mirror augmentation), best of 20" in table
    assert "`--compare mirrored`" in table and "`mirrored` on the validation games" in table


def test_ablate_command_trains_each_variant_with_the_same_steps(tmp_path):
    import json

    from training.cli import main

    args = ["ablate", "--data", str(DATA_NBA), "--out", str(tmp_path), "--runs", str(tmp_path / "runs")]
    args += ["--steps", "1", "--only", "edge combination", "--frame-stride", "5", "--max-val-rows", "50"]
    assert main(args) == 0
    results = json.loads((tmp_path / "ablations.json").read_text())
    assert set(results) == {"edge combine sum (default)", "edge combine mean"}
    assert all(r["runs"]["0"]["steps"] == 1 for r in results.values())
    assert "edge combine mean" in (tmp_path / "ablations.md").read_text()
    # A second invocation with the same budget keeps the finished runs instead of training them again.
    assert main(args) == 0
    assert json.loads((tmp_path / "ablations.json").read_text()) == results
    # Another group (as a second process would run it) joins the same file; the first group stays.
    other = [a if a != "edge combination" else "edge influence sum" for a in args]
    assert main(other) == 0
    joined = json.loads((tmp_path / "ablations.json").read_text())
    assert (
        set(joined) == set(results) | {"edge influence sum"}
        and joined["edge combine mean"] == results["edge combine mean"]
    )
    # A new budget replaces the table's runs: no row mixes two budgets.
    assert main([a if a != "1" else "2" for a in other]) == 0
    rebudgeted = json.loads((tmp_path / "ablations.json").read_text())
    assert set(rebudgeted) == {"edge influence sum"} and rebudgeted["edge influence sum"]["runs"]["0"]["steps"] == 2
