"""The JRDB / JTA readers on a fixture in Social-Transmotion's own layout (tests/motion/make_social_transmotion.py).

Expected sample counts, agent sets and slot orders are worked out by hand from the fixture's description;
the values are checked against ``their_samples``, a small reimplementation (written for this test from
the behaviour of Social-Transmotion's loader, no code of theirs) of how their pipeline builds samples.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from mergekit_dpt.cli import main
from mergekit_dpt.errors import DataError
from mergekit_dpt.motion.data.ndjson import FORMATS, file_samples, file_windows
from mergekit_dpt.motion.data.samples import MotionBatch, MotionLoader, MotionSamples
from mergekit_dpt.motion.data.spec import build_loaders, load_splits, parse_data_spec

FIXTURE = Path(__file__).parent / "data" / "social_transmotion"
JRDB, JTA = FIXTURE / "jrdb_2dbox", FIXTURE / "jta_all_visual_cues"
JRDB_TEST, JTA_TEST = JRDB / "test" / "scenes.ndjson", JTA / "test" / "scenes.ndjson"
ST = "social-transmotion"

# scene 0: the 16 of the 18 neighbours nearest at the last observed step, nearest first (4 and 14, the two
# farthest, drop); 20 (close only in the future), 21 (missing while observed), 23 (far), 25 (late) never count
DPT_SCENE0 = [1, 7, 19, 3, 13, 9, 5, 15, 11, 2, 16, 10, 6, 17, 12, 8, 18]
# theirs: all 18 and 20 (within 6 m at a future frame), in the order of the file's rows at frame 0
ST_SCENE0 = [1, 14, 20, 3, 19, 8, 2, 12, 7, 5, 16, 9, 4, 11, 18, 6, 13, 10, 17, 15]


def test_windows_agents_and_slot_orders_per_protocol() -> None:
    dpt, _, n_scenes, notes = file_windows(JRDB_TEST, "jrdb")
    st, _, _, st_notes = file_windows(JRDB_TEST, "jrdb", protocol=ST)
    assert n_scenes == 4
    # scene 1 has 42 frames: two windows; scene 2 (15 frames) none; scene 3's only window has no origin
    assert [(w.scene, w.frames[0]) for w in dpt] == [(0, 0), (1, 1002), (1, 1002 + 6 * 21)]
    assert [(w.scene, w.frames[0]) for w in st] == [(0, 0), (1, 1002), (1, 1002 + 6 * 21)]
    assert all(w.frames == list(range(w.frames[0], w.frames[0] + 6 * 21, 6)) for w in dpt)
    assert dpt[0].peds == DPT_SCENE0 and st[0].peds == ST_SCENE0
    # scene 1: ours picks per window (33 leaves, 32 arrives); theirs picks once per scene from its first 9
    # frames, in file order (31 before 33), so 33 keeps its slot in the second window and 32 never enters
    assert [w.peds for w in dpt[1:]] == [[30, 31, 33], [30, 31, 32]]
    assert [w.peds for w in st[1:]] == [[30, 31, 33], [30, 31, 33]]
    expected = {"short_scenes": 1, "short_scene_frames": 15, "tail_frames": 2, "no_origin": 1}
    assert notes == expected and st_notes == expected


def test_samples_keep_every_slot_of_theirs_uncapped() -> None:
    s, skipped = file_samples(JRDB_TEST, "jrdb", protocol=ST)
    assert skipped == 1 and len(s) == 3 and s.n_agents == len(ST_SCENE0)
    assert s.valid[0, :, 8].all()
    assert not s.valid[2, 2].any()  # 33 in the second window of scene 1: a slot of theirs with no position
    ours, _ = file_samples(JRDB_TEST, "jrdb")
    assert ours.n_agents == 17 and ours.valid[0, :, 8].all()
    assert not ours.valid[0, 0, 9 + 6]  # the primary's NaN row at step 15: a missing future step
    assert not ours.valid[0, DPT_SCENE0.index(9), 9 + 6 :].any()  # 9's NaN rows at steps 15..20


def their_samples(path: Path, fields: list[str], scale: float) -> list[tuple[list[int], np.ndarray, np.ndarray]]:
    """(slot order, trajectory (T, N, 2), cue (T, N, c)) per sample, as Social-Transmotion builds them: a scene's
    rows frame by frame over [s, e]; its frames are the primary's; other pedestrians by first appearance, if seen
    at one of those frames; drop those missing at one of the scene's first 9 frames, then those never within
    6 m (squared distance < 36); windows of 21 at stride 21; trajectories minus the primary's position at the
    window's step 8, cues minus the agent's own step 8, times ``scale``."""
    by_frame: dict[int, list[dict[str, float]]] = {}
    scenes: dict[int, dict[str, int]] = {}
    for line in path.read_text().splitlines():
        obj = json.loads(line)
        if "track" in obj:
            by_frame.setdefault(obj["track"]["f"], []).append(obj["track"])
        else:
            scenes[obj["scene"]["id"]] = obj["scene"]
    out = []
    for sc in scenes.values():
        rows = [t for f in range(sc["s"], sc["e"] + 1) for t in by_frame.get(f, [])]
        frames = sorted({int(t["f"]) for t in rows if t["p"] == sc["p"]})
        order = [sc["p"], *dict.fromkeys(int(t["p"]) for t in rows if t["p"] != sc["p"])]
        order = [p for p in order if any(t["p"] == p and t["f"] in frames for t in rows)]
        arr = np.full((len(frames), len(order), 2 + len(fields)), np.nan)
        for t in rows:
            if t["f"] in frames:
                arr[frames.index(int(t["f"])), order.index(int(t["p"]))] = [t[k] for k in ["x", "y", *fields]]
        keep = [0] + [n for n in range(1, len(order)) if not np.isnan(arr[:9, n, 0]).any()]
        arr, order = arr[:, keep], [order[n] for n in keep]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns
            near = np.nanmin(np.sum(np.square(arr[:, :, :2] - arr[:, :1, :2]), axis=2), axis=0) < 36
        arr, order = arr[:, near], [p for p, k in zip(order, near) if k]
        for j in range(0, len(frames) - 20, 21):
            w = arr[j : j + 21]
            out.append((order, (w[:, :, :2] - w[8:9, :1, :2]).astype(np.float32),
                        ((w[:, :, 2:] - w[8:9, :, 2:]) * scale).astype(np.float32)))
    return out


def assert_same_values(ours: MotionSamples, k: int, slots: list[int], traj: np.ndarray, cue: np.ndarray,
                       ours_cue: np.ndarray, ours_cue_valid: np.ndarray) -> None:
    """Sample ``k`` of ours against one of theirs, for their agents at our ``slots``: equal values, and missing
    (ours invalid) exactly where theirs are NaN."""
    t_ours = ours.traj[k][slots].transpose(1, 0, 2)  # (T, N, 2)
    v_ours = ours.valid[k][slots].T  # (T, N)
    assert (v_ours == ~np.isnan(traj).any(axis=-1)).all()
    assert (t_ours[v_ours] == traj[v_ours]).all()
    c_ours, cv_ours = ours_cue[k][slots].transpose(1, 0, 2), ours_cue_valid[k][slots].T  # (To, N, c), (To, N)
    assert (cv_ours == ~np.isnan(cue[:9]).any(axis=-1)).all()
    assert (c_ours[cv_ours] == cue[:9][cv_ours]).all()


@pytest.mark.parametrize("protocol", ["dpt", ST])
def test_every_kept_agent_has_their_values_exactly(protocol: str) -> None:
    theirs = [t for t in their_samples(JRDB_TEST, ["bb_left", "bb_top", "bb_width", "bb_height"], 0.25)
              if not np.isnan(t[1][8, 0]).any()]  # theirs is NaN everywhere without an origin: ours drops it
    windows, _, _, _ = file_windows(JRDB_TEST, "jrdb", protocol=protocol)
    ours, _ = file_samples(JRDB_TEST, "jrdb", protocol=protocol)
    assert len(theirs) == len(windows) == len(ours)
    for k, ((order, traj, cue), w) in enumerate(zip(theirs, windows)):
        if protocol == ST:
            assert w.peds == order
        common = [p for p in order if p in w.peds]
        cols = [order.index(p) for p in common]
        assert_same_values(ours, k, [w.peds.index(p) for p in common], traj[:, cols], cue[:, cols],
                           ours.cues["box2d"], ours.cue_valid["box2d"])


def test_jta_cues_have_their_values_exactly() -> None:
    ours, _ = file_samples(JTA_TEST, "jta", protocol=ST)
    (order, traj, cue), = their_samples(JTA_TEST, [k for c in FORMATS["jta"] for keys in c.keys for k in keys], 1.0)
    assert order == [1, 2, 3] and ours.n_agents == 3  # 3: 7 m away while observed, 1 m at the end
    slots = [0, 1, 2]
    at = 0
    for c in FORMATS["jta"]:
        width = sum(len(keys) for keys in c.keys)
        part = cue[:, :, at : at + width].reshape(*cue.shape[:2], len(c.keys), -1)  # (T, N, J, c)
        at += width
        values, valid = ours.cues[c.name], ours.cue_valid[c.name]
        if len(c.keys) == 1:  # a box: one token per step
            assert_same_values(ours, 0, slots, traj, part[:, :, 0], values, valid)
            continue
        for j in range(len(c.keys)):
            assert_same_values(ours, 0, slots, traj, part[:, :, j], values[:, :, :, j], valid[:, :, :, j])
    assert file_samples(JTA_TEST, "jta")[0].valid[0, :, 8].tolist()[:3] == [True, True, False]  # ours: no 3


def geometry(b: MotionBatch) -> list[np.ndarray]:
    """What a rotation about the vertical must keep, sample 0: per agent and observed step, the dot and cross
    products of its path (from its own step 8) with each 3D joint's displacement, the joints' heights, and the
    distances between agents."""
    traj = b.traj[0].numpy()  # (A, T, 2)
    path = traj[:, :9] - traj[:, 8:9]  # (A, To, 2)
    pose = b.cues["pose3d"][0].numpy()  # (A, To, J, 3)
    dot = np.einsum("atc,atjc->atj", path, pose[..., :2])
    cross = path[..., None, 0] * pose[..., 1] - path[..., None, 1] * pose[..., 0]
    return [dot, cross, pose[..., 2], np.linalg.norm(traj[:, None] - traj[None], axis=-1)]


def test_rotation_keeps_the_geometry_of_trajectory_and_3d_cues() -> None:
    s, _ = file_samples(JTA_TEST, "jta")
    plain = MotionLoader(s).collate(np.array([0]))
    turned = MotionLoader(s).collate(np.array([0]), np.array([1.1]))
    assert not np.allclose(plain.traj.numpy(), turned.traj.numpy())
    assert not np.allclose(plain.cues["pose3d"].numpy(), turned.cues["pose3d"].numpy())
    for a, b in zip(geometry(plain), geometry(turned)):
        np.testing.assert_allclose(a, b, atol=1e-5)
    for name in ("box3d", "box2d", "pose2d"):  # yaw displacements and image cues do not change
        assert (plain.cues[name] == turned.cues[name]).all()


@pytest.mark.filterwarnings("ignore:.*left out:UserWarning")
def test_protocol_is_a_data_option_with_its_own_cache_entry_and_rotation(tmp_path: Path) -> None:
    spec = parse_data_spec(f"jrdb:{JRDB}", protocol=ST)
    assert spec.protocol == ST and "protocol=social-transmotion" in spec.describe()
    assert parse_data_spec(f"jrdb:{JRDB}").protocol == "dpt"
    with pytest.warns(UserWarning, match=r"test split: 3 sample\(s\); left out 1 scene\(s\) with fewer than 21 "
                                         r"frames of their primary \(15 frames\); 2 frame\(s\) after"):
        splits = load_splits(spec, tmp_path)
    assert splits["test"].n_agents == 20
    with pytest.warns(UserWarning, match="no position at the last observed step"):
        load_splits(spec, tmp_path)  # from the cache: the same summary
    with pytest.warns(UserWarning):
        load_splits(parse_data_spec(f"jrdb:{JRDB}"), tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 6
    with pytest.raises(DataError, match="no cap"):
        parse_data_spec(f"jrdb:{JRDB}", protocol=ST, max_neighbours=8)
    with pytest.raises(DataError, match="JRDB / JTA"):
        parse_data_spec("synthetic:100", protocol=ST)
    assert build_loaders(parse_data_spec(f"jta:{JTA}", protocol=ST)).train.rotate is False  # theirs: no JTA rotation
    assert build_loaders(parse_data_spec(f"jta:{JTA}")).train.rotate is True
    assert build_loaders(parse_data_spec(f"jrdb:{JRDB}", protocol=ST)).train.rotate is True


def test_cli_evaluate_reports_left_out_data_and_never_nan() -> None:
    result = CliRunner().invoke(main, ["motion", "evaluate", "--data", f"jrdb:{JRDB}", "--protocol", ST,
                                       "--no-cache", "--json"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    row = json.loads(result.stdout)["rows"][0]
    assert row["n_samples"] == 3 and row["n_missing_plan_steps"] == 1 and row["n_no_plan_final"] == 0
    assert "NaN" not in result.stdout
    assert "Warning: " in result.stderr and "1 sample(s) whose primary has no position" in result.stderr
    assert "1 ego future step(s) without ground truth were not scored" in result.stderr
