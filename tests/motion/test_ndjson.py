"""Readers of Social-Transmotion's preprocessed JRDB / JTA ndjson, on fixtures written in that format."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mergekit_dpt.errors import DataError
from mergekit_dpt.motion.data.ndjson import file_samples
from mergekit_dpt.motion.data.spec import build_loaders, parse_data_spec

STEP = 6  # 15 Hz frames at 2.5 fps


def track(f: int, p: int, x: float, y: float, jta: bool) -> dict[str, Any]:
    t: dict[str, Any] = {"f": f, "p": p, "x": x, "y": y, "h": 1.7, "w": 0.5, "l": 0.4, "rot_z": 0.1 * p,
                         "bb_left": 100.0 * p + 4 * f, "bb_top": 50.0, "bb_width": 40.0, "bb_height": 120.0}
    if jta:
        for j in range(22):
            t |= {f"x{j}": x + 0.01 * j, f"y{j}": y, f"z{j}": 0.05 * j + 0.001 * f,
                  f"xx{j}": 300.0 + j + f, f"yy{j}": 200.0 + j}
    return t


def write_file(path: Path, jta: bool = False) -> Path:
    """Scene 0: primary 1 walks along x (0.4 m per step); ped 2 walks beside it 1 m away; ped 3 misses
    an observed frame (dropped); ped 4 is 10 m away (dropped); ped 5 leaves after the observed steps
    (kept, future invalid). Scene 1: only 15 frames of primary 6 (skipped)."""
    lines = [{"scene": {"id": 0, "p": 1, "s": 0, "e": 20 * STEP, "fps": 2.5, "tag": [1, []]}},
             {"scene": {"id": 1, "p": 6, "s": 0, "e": 20 * STEP, "fps": 2.5, "tag": [1, []]}}]
    for k in range(21):
        f = k * STEP
        lines.append({"track": track(f, 1, 0.4 * k, 0.0, jta)})
        lines.append({"track": track(f, 2, 0.4 * k, 1.0, jta)})
        if k != 3:
            lines.append({"track": track(f, 3, 0.4 * k, -1.0, jta)})
        lines.append({"track": track(f, 4, 0.4 * k, 10.0, jta)})
        if k < 11:
            lines.append({"track": track(f, 5, 2.0, 2.0, jta)})
        if k < 15:
            lines.append({"track": track(f, 6, -30.0, 0.2 * k, jta)})
    path.write_text("".join(json.dumps(obj) + "\n" for obj in lines))
    return path


def test_jrdb_scene_rules_and_box_cue(tmp_path: Path) -> None:
    s, skipped = file_samples(write_file(tmp_path / "a.ndjson"), "jrdb", max_neighbours=4)
    assert len(s) == 1 and skipped == 1
    real = s.valid[0, :, 8]
    assert real.tolist() == [True, True, True, False, False]  # primary, ped 2, ped 5
    assert s.valid[0, 2, 9:].tolist() == [True, True] + [False] * 10  # ped 5 leaves after step 10
    np.testing.assert_allclose(s.traj[0, 0, 9:, 0], 0.4 * np.arange(1, 13), atol=1e-5)
    np.testing.assert_allclose(s.traj[0, 1, 8], [0.0, 1.0], atol=1e-6)
    box = s.cues["box2d"][0, 1]  # ped 2: bb_left grows 4 px per frame = 24 px per step; times 0.25
    np.testing.assert_allclose(box[:, 0], 0.25 * 24 * (np.arange(9) - 8), atol=1e-4)
    np.testing.assert_allclose(box[:, 1:], 0.0)
    assert s.cue_valid["box2d"][0, :3].all() and not s.cue_valid["box2d"][0, 3:].any()


def test_jta_pose_cues(tmp_path: Path) -> None:
    s, _ = file_samples(write_file(tmp_path / "a.ndjson", jta=True), "jta", max_neighbours=4)
    assert set(s.cues) == {"box3d", "box2d", "pose3d", "pose2d"}
    assert s.cues["pose3d"].shape == (1, 5, 9, 22, 3) and s.cues["pose2d"].shape == (1, 5, 9, 22, 2)
    # the 3D joints of the primary move with it along x (0.4 m per step) and rise 0.006 m per step in z
    np.testing.assert_allclose(s.cues["pose3d"][0, 0, :, 5, 0], 0.4 * (np.arange(9) - 8), atol=1e-5)
    np.testing.assert_allclose(s.cues["pose3d"][0, 0, :, 5, 2], 0.006 * (np.arange(9) - 8), atol=1e-5)
    np.testing.assert_allclose(s.cues["box2d"][0, 0, :, 0], 24.0 * (np.arange(9) - 8), atol=1e-4)  # JTA: no 0.25


def test_spec_reads_the_three_split_folders(tmp_path: Path) -> None:
    for split in ("train", "val", "test"):
        (tmp_path / split).mkdir()
        write_file(tmp_path / split / "scenes.ndjson", jta=True)
    spec = parse_data_spec(f"jta:{tmp_path}", max_neighbours=4)
    assert spec.cues == ("box3d", "box2d", "pose3d", "pose2d")
    with pytest.warns(UserWarning, match=r"left out 1 scene\(s\) with fewer than 21 frames"):  # one per split
        batch = next(iter(build_loaders(spec, 8).test))
    assert batch.cues["pose2d"].shape == (1, 3, 9, 22, 2)  # trimmed to the 3 real agents


def test_missing_split_and_bad_lines(tmp_path: Path) -> None:
    (tmp_path / "train").mkdir()
    spec = parse_data_spec(f"jrdb:{tmp_path}")
    with pytest.raises(DataError, match=r"train: no \*\.ndjson"):
        build_loaders(spec)
    bad = tmp_path / "train" / "bad.ndjson"
    bad.write_text('{"track": {"f": 0}}\n')
    with pytest.raises(DataError, match=r"bad\.ndjson:1"):
        file_samples(bad, "jrdb")


def test_a_nan_position_is_a_missing_step_but_half_a_nan_is_an_error(tmp_path: Path) -> None:
    lines = write_file(tmp_path / "a.ndjson").read_text().splitlines()
    objs = [json.loads(line) for line in lines]
    row = next(i for i, o in enumerate(objs) if o.get("track", {}).get("p") == 2 and o["track"]["f"] == 12 * STEP)
    objs[row]["track"] |= {"x": float("nan"), "y": float("nan")}  # ped 2 not seen at future step 12
    path = tmp_path / "b.ndjson"
    path.write_text("".join(json.dumps(o) + "\n" for o in objs))
    assert "NaN" in path.read_text()
    s, _ = file_samples(path, "jrdb", max_neighbours=4)
    assert s.valid[0, 1].tolist() == [True] * 12 + [False] + [True] * 8
    objs[row]["track"]["y"] = 1.0
    path.write_text("".join(json.dumps(o) + "\n" for o in objs))
    with pytest.raises(DataError, match=rf"b\.ndjson:{row + 1}: track field 'x' is nan but the other coordinate"):
        file_samples(path, "jrdb")


def test_a_window_with_a_frame_gap_is_left_out_by_dpt_and_kept_by_social_transmotion(tmp_path: Path) -> None:
    """Primary 1 and ped 2 seen at steps 0..9 and 11..21: 21 frames of the primary, one gap (step 10)."""
    lines = [{"scene": {"id": 0, "p": 1, "s": 0, "e": 21 * STEP, "fps": 2.5}}]
    for k in [*range(10), *range(11, 22)]:
        lines += [{"track": track(k * STEP, p, 0.4 * k, y, False)} for p, y in ((1, 0.0), (2, 1.0))]
    path = tmp_path / "gap.ndjson"
    path.write_text("".join(json.dumps(o) + "\n" for o in lines))
    with pytest.raises(DataError, match=r"none of its 1 scene\(s\).*1 window\(s\) had a gap"):
        file_samples(path, "jrdb")
    s, _ = file_samples(path, "jrdb", protocol="social-transmotion")
    assert len(s) == 1 and s.meta[0].tolist() == [0, 0, 1] and s.n_agents == 2
