"""Hostile JRDB / JTA ndjson inputs to ``dptmerge motion``: one ``Error:`` line naming the file, line and
field (a DataError at the API), never a traceback, a hang, or a run on garbage."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from mergekit_dpt.errors import DataError
from mergekit_dpt.motion.data.ndjson import file_samples
from mergekit_dpt.motion.data.spec import build_loaders, parse_data_spec
from tests.adversarial.contract import Outcome, assert_nothing_written, assert_user_error, cli, sha256_of
from tests.adversarial.motion_files import edit_track, make_fifo, ndjson_lines, ndjson_root, no_hang
from tests.helpers import one_torch_thread  # noqa: F401  (autouse)

LINES = ndjson_lines()  # line 1: the scene; lines 2, 3: frame 0 of pedestrians 1, 2; ... 43 lines


def pretrain(kind: str, root: Path, out: Path, *extra: object) -> Outcome:
    return cli("motion", "pretrain", "--data", f"{kind}:{root}", "--config", "tiny", "--epochs", "1",
               "--no-cache", "-o", out, *extra)


def _scene(**changes: object) -> str:
    obj = json.loads(LINES[0])
    obj["scene"].update(changes)
    return json.dumps(obj)


CORRUPT: dict[str, tuple[list[str], tuple[str, ...]]] = {  # lines of the extra training file -> what is named
    "a line that is not JSON": ([*LINES, '{"track": {"f": 0,'], (":44:", "not JSON")),
    "a JSON array": ([*LINES, "[1, 2]"], (":44:", "expected one JSON object", "list [1, 2]")),
    "neither scene nor track": ([*LINES, '{"person": {}}'], (":44:", "expected one JSON object")),
    "both scene and track": ([*LINES, '{"scene": {}, "track": {}}'], (":44:", "expected one JSON object")),
    "deeply nested": ([*LINES, "[" * 100_000 + "]" * 100_000], (":44:", "not JSON")),
    "a scene without 'p'": ([json.dumps({"scene": {"s": 0, "e": 120}}), *LINES[1:]], (":1:", "no 'p' field")),
    "a scene 'p' of 1.5": ([_scene(p=1.5), *LINES[1:]], (":1:", "'p' must be a whole number")),
    "a scene 's' string": ([_scene(s="0"), *LINES[1:]], (":1:", "'s' must be a whole number", 'str "0"')),
    "a track that is a list": ([*LINES, '{"track": [0, 1, 2.0, 3.0]}'], (":44:", "'track' must be a JSON object")),
    "a track without 'x'": (edit_track(LINES, 1, x=...), (":2:", "no 'x' field")),
    "a track without 'f'": (edit_track(LINES, 2, f=...), (":3:", "no 'f' field")),
    "'f' is a list": (edit_track(LINES, 2, f=[0]), (":3:", "'f' must be a whole number")),
    "'x' is a string": (edit_track(LINES, 1, x="0.0"), (":2:", "'x' must be a number", 'str "0.0"')),
    "'y' is a list": (edit_track(LINES, 1, y=[0.0, 1.0]), (":2:", "'y' must be a number")),
    "'x' is true": (edit_track(LINES, 1, x=True), (":2:", "'x' must be a number", "bool")),
    "'x' is NaN": (edit_track(LINES, 3, x=math.nan), (":4:", "'x' is nan")),
    "'y' is -Infinity": (edit_track(LINES, 3, y=-math.inf), (":4:", "'y' is -inf")),
    "a box field is a string": (edit_track(LINES, 5, bb_left="12"), (":6:", "'bb_left' must be a number")),
    "a box field is Infinity": (edit_track(LINES, 5, bb_top=math.inf), (":6:", "'bb_top' is inf")),
    "a duplicate track": ([*LINES, LINES[1]], (":44:", "pedestrian 1 at frame 0 again (first on line 2)")),
    "an empty file": ([], ("no 'scene' line", "no lines at all")),
    "tracks without a scene": (LINES[1:], ("no 'scene' line", "only 42 track line(s)")),
    "a scene of 20 frames": ([_scene(e=19 * 6), *LINES[1:]], ("none of its 1 scene(s)", "has 20")),
}


@pytest.mark.parametrize("case", CORRUPT, ids=list(CORRUPT))
def test_a_corrupt_jrdb_file_is_one_error_naming_it(tmp_path: Path, case: str) -> None:
    lines, named = CORRUPT[case]
    root = ndjson_root(tmp_path / "jrdb")
    bad = root / "train" / "b.ndjson"  # beside a good file: a bad file is never skipped
    bad.write_text("".join(line + "\n" for line in lines))
    before = sha256_of([root])
    out = tmp_path / "model.safetensors"
    assert_user_error(pretrain("jrdb", root, out), bad, *named)
    assert_nothing_written(out)
    assert sha256_of([root]) == before
    with pytest.raises(DataError, match=r"b\.ndjson"):
        build_loaders(parse_data_spec(f"jrdb:{root}"))


@pytest.mark.parametrize(("field", "value", "named"), [
    ("x7", "0.5", "'x7' must be a number"), ("yy21", [1.0], "'yy21' must be a number"),
    ("z0", -math.inf, "'z0' is -inf"), ("h", False, "'h' must be a number"),
])
def test_a_corrupt_jta_cue_is_one_error_naming_line_and_field(tmp_path: Path, field: str, value: object,
                                                              named: str) -> None:
    root = ndjson_root(tmp_path / "jta", jta=True)
    bad = root / "val" / "a.ndjson"
    bad.write_text("\n".join(edit_track(ndjson_lines(jta=True), 7, **{field: value})) + "\n")
    assert_user_error(pretrain("jta", root, tmp_path / "m.safetensors"), bad, ":8:", named)


def test_binary_and_undecodable_files(tmp_path: Path) -> None:
    root = ndjson_root(tmp_path / "jrdb")
    bad = root / "test" / "b.ndjson"
    bad.write_bytes(LINES[0].encode() + b"\n\x00\x01\x02garbage\n")
    assert_user_error(pretrain("jrdb", root, tmp_path / "m.safetensors"), bad, ":2:", "binary file")
    bad.write_bytes(LINES[0].encode() + b'\n{"track": {"f": 0, "p": 1, "x": 0.0, "y": "\xe9"}}\n')
    assert_user_error(pretrain("jrdb", root, tmp_path / "m.safetensors"), bad, ":2:", "not UTF-8")


def test_a_folder_named_like_a_data_file(tmp_path: Path) -> None:
    root = ndjson_root(tmp_path / "jrdb")
    (root / "train" / "b.ndjson").mkdir()
    assert_user_error(pretrain("jrdb", root, tmp_path / "m.safetensors"), root / "train" / "b.ndjson", "is a folder")


def test_a_named_pipe_does_not_hang(tmp_path: Path) -> None:
    root = ndjson_root(tmp_path / "jrdb")
    bad = make_fifo(root / "val" / "b.ndjson")
    with no_hang():
        outcome = pretrain("jrdb", root, tmp_path / "m.safetensors")
    assert_user_error(outcome, bad, "not a regular file")


def test_a_missing_split_folder(tmp_path: Path) -> None:
    root = ndjson_root(tmp_path / "jrdb")
    for f in (root / "val").iterdir():
        f.unlink()
    (root / "val").rmdir()
    assert_user_error(pretrain("jrdb", root, tmp_path / "m.safetensors"), root / "val", "no *.ndjson files")


# what the format allows: these must keep working -------------------------------------------------------------
def test_the_clean_fixture_trains(tmp_path: Path) -> None:
    root = ndjson_root(tmp_path / "jrdb")
    out = tmp_path / "model.safetensors"
    outcome = pretrain("jrdb", root, out, "--json")
    assert outcome.exit_code == 0, outcome.stderr
    assert '"n_train": 1' in outcome.stdout and out.is_file()


def test_null_or_nan_cue_values_mark_a_missing_cue(tmp_path: Path) -> None:
    """Only an observed step's cue is used: null and NaN both make it invalid, the sample stays."""
    lines = edit_track(edit_track(LINES, 5, bb_left=None), 7, bb_top=math.nan)  # pedestrian 1, frames 2 and 3
    path = tmp_path / "a.ndjson"
    path.write_text("\n".join(lines) + "\n")
    s, skipped = file_samples(path, "jrdb", max_neighbours=2)
    assert len(s) == 1 and skipped == 0
    assert s.cue_valid["box2d"][0, 0].tolist() == [True, True, False, False, True, True, True, True, True]
    assert np.isfinite(s.cues["box2d"]).all()


def test_scenes_that_do_not_fit_are_skipped_when_another_fits(tmp_path: Path) -> None:
    path = tmp_path / "a.ndjson"
    short = json.dumps({"scene": {"id": 1, "p": 2, "s": 0, "e": 60}})  # 11 frames of pedestrian 2: skipped
    path.write_text("\n".join([*LINES, short, ""]) + "\n\n")  # blank lines are fine
    s, skipped = file_samples(path, "jrdb")
    assert len(s) == 1 and skipped == 1
