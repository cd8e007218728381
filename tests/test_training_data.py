"""Loaders and snapshots on the small excerpts under tests/data (cut from the real files)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from model.config import ModelConfig
from model.graph import build_batch
from training import data as D
from training.config import TrainConfig
from training.train import load_recordings, precompute

DATA = Path(__file__).parent / "data"
ETH = DATA / "eth_ucy"
NBA = DATA / "nba"
CFG = ModelConfig()


def test_eth_ucy_loader_reads_frames_tracks_and_metres():
    [rec] = D.load_eth_ucy(ETH, "eth", "test")
    assert rec.name == "eth/test/biwi_eth.txt"
    assert rec.dt == 0.4
    assert rec.first_frame == 78  # the first line is frame 780
    assert rec.positions.shape[-1] == 2
    # first line: 780 1.0 8.46 3.59 -> track "1" at frame index 0
    track = rec.track_ids.index("1")
    np.testing.assert_allclose(rec.positions[0, track], [8.46, 3.59])
    assert set(rec.types) == {"PEDESTRIAN"}


def test_eth_ucy_missing_split_folder_names_it(tmp_path):
    with pytest.raises(D.DataError, match=r"hotel[/\\]train"):
        D.load_eth_ucy(tmp_path, "hotel", "train")


def test_eth_ucy_empty_folder_names_it(tmp_path):
    (tmp_path / "eth" / "val").mkdir(parents=True)
    with pytest.raises(D.DataError, match=r"no .txt files"):
        D.load_eth_ucy(tmp_path, "eth", "val")


def test_eth_ucy_missing_file_names_it(tmp_path):
    with pytest.raises(D.DataError, match=r"nope.txt: no such file"):
        D.read_eth_ucy_file(tmp_path / "nope.txt")


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        ("10\t1.0\t2.0\n", "expected 4 tab-separated fields, got 3"),
        ("10\t1.0\tabc\t2.0\n", "not a number"),
        ("10\t1.0\tnan\t2.0\n", "NaN or infinite"),
        ("15\t1.0\t1.0\t2.0\n", "not a multiple of 10"),
    ],
)
def test_eth_ucy_malformed_line_names_file_and_line(tmp_path, line, reason):
    path = tmp_path / "bad.txt"
    path.write_text("0\t1.0\t1.0\t2.0\n" + line)
    with pytest.raises(D.DataError, match=rf"bad.txt:2: .*{reason}"):
        D.read_eth_ucy_file(path)


def test_eth_ucy_empty_file_is_an_error(tmp_path):
    path = tmp_path / "empty.txt"
    path.write_text("\n")
    with pytest.raises(D.DataError, match=r"empty.txt: the file holds no rows"):
        D.read_eth_ucy_file(path)


def test_nba_loader_converts_to_metres_and_splits_examples():
    recs = D.load_nba(NBA, "train")
    raw = np.load(NBA / "player_coords_train__with_5_games.npy")
    assert [len(r.positions) for r in recs] == [23, 51]
    np.testing.assert_allclose(recs[1].positions[0], raw[23] * [28.65, 15.24])
    assert recs[0].dt == 0.2
    assert recs[0].types[:5] == ("CLE_FORWARD", "CLE_FORWARD", "CLE_CENTER", "CLE_GUARD", "CLE_GUARD")
    assert recs[0].types[5:] == ("OPP_FORWARD", "OPP_FORWARD", "OPP_CENTER", "OPP_GUARD", "OPP_GUARD")
    assert D.nba_node_types("team") == ("CLE", "OPP")


def test_nba_one_step_example_gives_no_snapshot():
    recs = D.load_nba(NBA, "val")
    assert [len(r.positions) for r in recs] == [144, 1]
    assert D.all_snapshots(recs[1:], history_points=9, horizon=15) == []


def test_nba_test_games_are_not_loadable():
    with pytest.raises(ValueError, match="held back"):
        D.load_nba(NBA, "test")


def test_nba_missing_and_malformed_files_are_named(tmp_path):
    with pytest.raises(D.DataError, match=r"player_coords_train__with_5_games.npy: no such file"):
        D.load_nba(tmp_path, "train")
    np.save(tmp_path / "player_coords_train__with_5_games.npy", np.zeros((5, 9, 2)))
    np.save(tmp_path / "example_stop_idxs_train__with_5_games.npy", np.array([-1, 4]))
    with pytest.raises(D.DataError, match=r"player_coords_train__with_5_games.npy: expected shape \(T, 10, 2\)"):
        D.load_nba(tmp_path, "train")
    np.save(tmp_path / "player_coords_train__with_5_games.npy", np.zeros((5, 10, 2)))
    np.save(tmp_path / "example_stop_idxs_train__with_5_games.npy", np.array([-1, 3]))
    with pytest.raises(D.DataError, match=r"example_stop_idxs_train__with_5_games.npy: expected increasing"):
        D.load_nba(tmp_path, "train")
    (tmp_path / "example_stop_idxs_train__with_5_games.npy").write_text("not numpy")
    with pytest.raises(D.DataError, match=r"not a readable .npy array"):
        D.load_nba(tmp_path, "train")


def _toy_recording() -> D.Recording:
    """Three tracks over 30 frames: one always there, one starting at 5, one ending at 20."""
    f = np.arange(30, dtype=np.float64)
    pos = np.full((30, 3, 2), np.nan)
    pos[:, 0] = np.stack([0.3 * f, 0.0 * f], axis=1)
    pos[5:, 1] = np.stack([1.0 + 0.2 * f[5:], 1.0 + 0.1 * f[5:]], axis=1)
    pos[:21, 2] = np.stack([2.0 - 0.1 * f[:21], 0.5 + 0 * f[:21]], axis=1)
    return D.Recording("toy", pos, ("PEDESTRIAN",) * 3, ("a", "b", "c"), 0.4)


def test_snapshot_holds_every_visible_agent_and_only_full_futures():
    snaps = {s.frame: s for s in D.snapshots(_toy_recording(), history_points=9, horizon=12)}
    s = snaps[10]
    assert [a.id for a in s.scene.agents] == ["a", "b", "c"]
    assert [len(a.history) for a in s.scene.agents] == [9, 6, 9]  # b appeared at frame 5
    full = np.isfinite(s.future).all(axis=(1, 2))
    assert full.tolist() == [True, True, False]  # c leaves at frame 20 < 10 + 12
    np.testing.assert_allclose(s.future[0, 0], [0.3 * 11, 0.0])
    assert max(snaps) == 29 - 12 + 0  # the last frame with a full 12-step future
    assert min(snaps) == 0


def test_min_history_points_keeps_short_tracks_as_neighbours_only():
    snaps = {s.frame: s for s in D.snapshots(_toy_recording(), history_points=9, horizon=12, min_history_points=8)}
    s = snaps[8]
    assert [len(a.history) for a in s.scene.agents] == [9, 4, 9]
    assert np.isfinite(s.future).all(axis=(1, 2)).tolist() == [True, False, True]


def test_features_at_t_do_not_change_when_positions_after_t_change():
    rec = _toy_recording()
    t = 12
    changed = rec.positions.copy()
    changed[t + 1 :] += np.random.default_rng(0).normal(size=changed[t + 1 :].shape) * 5.0
    other = D.Recording(rec.name, changed, rec.types, rec.track_ids, rec.dt)
    snap = next(s for s in D.snapshots(rec, history_points=9, horizon=12) if s.frame == t)
    snap2 = next(s for s in D.snapshots(other, history_points=9, horizon=12) if s.frame == t)
    for cfg in (CFG, CFG.replace(use_acceleration=True)):
        a = build_batch([snap.scene], cfg)
        b = build_batch([snap2.scene], cfg)
        for x, y in zip(a.network_inputs(), b.network_inputs(), strict=True):
            assert torch.equal(x, y)
    assert not np.allclose(snap.future, snap2.future)


def test_velocity_features_are_backward_differences():
    snap = next(s for s in D.snapshots(_toy_recording(), history_points=9, horizon=12) if s.frame == 10)
    batch = build_batch([snap.scene], CFG)
    row = int(np.nonzero(batch.row_agent == 0)[0][0])
    # agent a moves 0.3 m per frame along x: 0.75 m/s, at every step with a previous point
    np.testing.assert_allclose(batch.history[row, :, 2].numpy(), 0.75, rtol=1e-5)


def test_conditioning_takes_an_agent_with_a_full_future_out_of_the_rows():
    snap = next(s for s in D.snapshots(_toy_recording(), history_points=9, horizon=12) if s.frame == 10)
    cond = D.with_conditioning(snap, np.random.default_rng(0))
    assert cond.scene.conditioning is not None
    pick = [a.id for a in snap.scene.agents].index(cond.scene.conditioning.agent_id)
    np.testing.assert_array_equal(cond.scene.conditioning.plans[0], snap.future[pick])
    assert not np.isfinite(cond.future[pick]).any()
    [batch] = precompute([cond], CFG, 0.0, 0)
    assert pick not in batch.row_agent.tolist()
    assert batch.plan.shape == (batch.num_rows, 12, 4)


def test_precompute_batches_with_and_without_plans_concatenate():
    snaps = list(D.snapshots(_toy_recording(), history_points=9, horizon=12))
    batches = precompute(snaps, CFG, 0.5, 0)
    assert any(bool(b.plan_mask.any()) for b in batches)
    merged = type(batches[0]).concat(batches)
    assert merged.num_rows == sum(b.num_rows for b in batches)
    assert merged.future.shape == (merged.num_rows, 12, 4)


def test_rotation_augmentation_preserves_norms_of_features():
    snap = next(s for s in D.snapshots(_toy_recording(), history_points=9, horizon=12) if s.frame == 10)
    [batch] = precompute([snap], CFG, 0.0, 0)
    turned = batch.rotate(torch.full((batch.num_rows,), 0.7))
    for a, b in ((batch.history, turned.history), (batch.future, turned.future)):
        na = a.reshape(a.shape[0], -1, 2).norm(dim=-1)
        nb = b.reshape(b.shape[0], -1, 2).norm(dim=-1)
        torch.testing.assert_close(na, nb)
    assert not torch.allclose(batch.history, turned.history)


def test_mirror_augmentation_changes_the_sign_of_x_or_y_features_row_by_row():
    snap = next(s for s in D.snapshots(_toy_recording(), history_points=9, horizon=12) if s.frame == 10)
    [batch] = precompute([snap], CFG, 0.0, 0)
    assert batch.num_rows >= 2
    flip_x = torch.zeros(batch.num_rows, dtype=torch.bool)
    flip_x[0] = True
    flip_y = torch.zeros(batch.num_rows, dtype=torch.bool)
    flip_y[1] = True
    mirrored = batch.mirror(flip_x, flip_y)
    for name in ("history", "future", "neighbors"):
        a = getattr(batch, name).reshape(batch.num_rows, -1, 2)
        b = getattr(mirrored, name).reshape(batch.num_rows, -1, 2)
        torch.testing.assert_close(b[0], a[0] * torch.tensor([-1.0, 1.0]), rtol=0, atol=0)
        torch.testing.assert_close(b[1], a[1] * torch.tensor([1.0, -1.0]), rtol=0, atol=0)
        torch.testing.assert_close(b[2:], a[2:], rtol=0, atol=0)
    back = mirrored.mirror(flip_x, flip_y)
    torch.testing.assert_close(back.history, batch.history, rtol=0, atol=0)
    assert not torch.equal(mirrored.history, batch.history)


def test_nba_early_stopping_holds_out_training_examples_not_the_validation_games():
    held = TrainConfig(dataset="nba", nba_holdout_every=2)
    train = [r.name for r in load_recordings(held, NBA, "train")]
    val = [r.name for r in load_recordings(held, NBA, "val")]
    assert train == ["nba/train/example1"]
    assert val == ["nba/train/example2"]
    games = TrainConfig(dataset="nba", nba_holdout_every=0)
    assert [r.name for r in load_recordings(games, NBA, "val")] == ["nba/val/example1", "nba/val/example2"]
    assert [r.name for r in load_recordings(games, NBA, "train")] == ["nba/train/example1", "nba/train/example2"]
    with pytest.raises(ValueError, match="nba_holdout_every"):
        TrainConfig(dataset="nba", nba_holdout_every=1)
