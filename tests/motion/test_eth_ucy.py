from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mergekit_dpt.errors import DataError
from mergekit_dpt.motion.data.eth_ucy import fold_sources, read_scene, scene_samples
from mergekit_dpt.motion.data.spec import load_splits, parse_data_spec
from tests.motion.builders import require_shared


def write_scene(path: Path, rows: list[tuple[float, float, float, float]]) -> Path:
    path.write_text("".join(f"{f}\t{p}\t{x}\t{y}\n" for f, p, x, y in rows))
    return path


def walkers(n_frames: int = 30, step: int = 10) -> list[tuple[float, float, float, float]]:
    rows = []
    for k in range(n_frames):
        f = k * step
        rows.append((f, 1, 0.4 * k, 0.0))  # moves 0.4 m per step: an ego
        rows.append((f, 2, 0.4 * k, 1.0))  # a neighbour 1 m away
        rows.append((f, 3, 5.0, 5.0))  # stands still (never an ego), 5 m+ away
        if k >= 5:
            rows.append((f, 4, 0.4 * k, -20.0))  # far away: never a neighbour
    return rows


def test_window_rules_on_a_hand_made_scene(tmp_path: Path) -> None:
    s = scene_samples(read_scene(write_scene(tmp_path / "s.txt", walkers())), max_neighbours=4)
    # 30 frames -> 10 windows; egos: peds 1 and 2 (ped 4 moves too, from window 5 on, but alone)
    assert len(s) == 10 * 2 + 5
    first = s.meta[:, 2] == 1
    assert (s.valid[first][:, 1:, 8].sum(axis=1) == 2).all()  # ped 2 (1 m away), ped 3 (standing, 5-6 m)
    np.testing.assert_allclose(s.traj[:, 0, 8], 0.0)
    np.testing.assert_allclose(s.traj[first][:, 0, 9:, 0], 0.4 * np.arange(1, 13)[None].repeat(first.sum(), 0),
                               atol=1e-5)


def test_a_frame_gap_breaks_windows(tmp_path: Path) -> None:
    rows = [r for r in walkers() if r[0] != 150]  # frame 150 missing: no window may span it
    s = scene_samples(read_scene(write_scene(tmp_path / "s.txt", rows)))
    starts = np.unique(s.meta[:, 1])
    assert all(f + 200 < 150 or f > 150 for f in starts)


def test_a_scene_file_that_is_not_four_columns(tmp_path: Path) -> None:
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n")
    with pytest.raises(DataError, match=r"bad\.txt"):
        read_scene(bad)


def test_spec_errors(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="not found"):
        parse_data_spec(f"eth_ucy:{tmp_path / 'nowhere'}", fold="hotel")
    with pytest.raises(DataError, match="fold"):
        parse_data_spec(f"eth_ucy:{tmp_path}")
    with pytest.raises(DataError, match="all_data"):
        fold_sources(tmp_path, "hotel")


def test_shared_scene_counts_match_the_reference_table() -> None:
    root = require_shared()
    # motion-model.md §4.2: ego samples at stride 1 and 21
    for name, n1, n21 in [("all_data/biwi_hotel.txt", 470, 18), ("eth_2p5fps/biwi_eth_2p5fps.txt", 2234, 100),
                          ("all_data/biwi_eth.txt", 295, 15)]:
        rows = read_scene(root / name)
        assert len(scene_samples(rows)) == n1
        assert len(scene_samples(rows, stride=21)) == n21


def test_shared_folds() -> None:
    root = require_shared()
    hotel = fold_sources(root, "hotel")
    assert [s.name for s in hotel["test"]] == ["biwi_hotel"]
    assert "biwi_hotel" not in {s.name for s in hotel["train"]}
    eth_train = next(s for s in hotel["train"] if s.name == "biwi_eth")
    assert eth_train.path.name == "biwi_eth_2p5fps.txt" and eth_train.hi == 0.8
    sgan = fold_sources(root, "eth", eth_source="sgan")
    assert sgan["test"][0].path.name == "biwi_eth.txt"
    assert [s.name for s in fold_sources(root, "univ")["test"]] == ["students001", "students003"]
    with pytest.raises(DataError, match="crowds_zara02"):
        fold_sources(root, "zara2")
    with pytest.raises(DataError, match="unknown fold"):
        fold_sources(root, "mars")


def test_shared_hotel_fold_splits(tmp_path: Path) -> None:
    root = require_shared()
    spec = parse_data_spec(f"eth_ucy:{root}", fold="hotel", stride=21, max_neighbours=8)
    splits = load_splits(spec, cache_dir=tmp_path)
    assert len(splits["test"]) == 470  # the test split always uses every window
    assert splits["train"].n_agents == 9 and len(splits["train"]) > 500
    assert len(list(tmp_path.glob("eth_ucy-*.npz"))) == 3
    again = load_splits(spec, cache_dir=tmp_path)
    np.testing.assert_array_equal(again["val"].traj, splits["val"].traj)
