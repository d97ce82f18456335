"""Hostile ETH/UCY inputs to ``dptmerge motion``: each is one ``Error:`` line naming the file (and line), or
a DataError at the API; never a traceback, a hang, or a run on garbage. Well-formed oddities still work.

JRDB/JTA ndjson inputs: test_motion_ndjson_inputs.py; non-motion checkpoints: test_motion_checkpoints.py.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from mergekit_dpt.errors import DataError
from mergekit_dpt.motion.data.eth_ucy import read_scene, scene_samples
from mergekit_dpt.motion.data.spec import build_loaders, load_splits, parse_data_spec
from tests.adversarial.contract import Outcome, assert_nothing_written, assert_user_error, cli, sha256_of
from tests.adversarial.motion_files import (
    eth_ucy_root,
    make_fifo,
    no_hang,
    scene_text,
    train_file,
    walkers,
)
from tests.helpers import one_torch_thread  # noqa: F401  (autouse)
from tests.motion.builders import SHARED_ETH_UCY

GOOD = scene_text(walkers())  # 90 rows: frames 0..290, pedestrians 1, 2, 3


def pretrain(root: Path, out: Path, *extra: object) -> Outcome:
    return cli("motion", "pretrain", "--data", f"eth_ucy:{root}", "--fold", "hotel", "--config", "tiny",
               "--epochs", "1", "--no-cache", "-o", out, *extra)


@pytest.fixture
def root(tmp_path: Path) -> Path:
    return eth_ucy_root(tmp_path / "eth_ucy")


CORRUPT: dict[str, tuple[bytes, tuple[str, ...]]] = {  # content of the training file -> what the error names
    "non-numeric token": (b"0\t1\tabc\t2\n" + GOOD.encode(), (":1:", "'abc' is not a number")),
    "five columns": (b"0\t1\t2\t3\t4\n", (":1:", "5 column(s)")),
    "a 3-column line": (GOOD.encode() + b"300\t1\t2.0\n", (":91:", "3 column(s)")),
    "binary garbage": (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" * 8, (":3:", "binary file")),
    "NUL bytes": (GOOD.encode() + b"\x00" * 64, (":91:", "binary file")),
    "latin-1 text": (GOOD.replace("0.0", "0,0\xe9", 1).encode("latin-1"), (":1:", "not UTF-8")),
    "an empty file": (b"", ("holds no rows",)),
    "only blanks and comments": (b"\n  \n# frame ped x y\n", ("holds no rows",)),
    "NaN coordinate": (GOOD.replace("0.4\t0.0", "nan\t0.0", 1).encode(), (":4:", "x is nan")),
    "Inf coordinate": (GOOD.replace("0.4\t1.0", "0.4\t-inf", 1).encode(), (":5:", "y is -inf")),
    "duplicate (frame, pedestrian)": (GOOD.encode() + b"0\t1\t9.0\t9.0\n", ("lines 1 and 91", "pedestrian 1 at")),
    "fractional pedestrian id": (GOOD.replace("\t2\t", "\t2.5\t", 1).encode(), (":2:", "pedestrian id 2.5")),
    "fractional frame": (GOOD.replace("10\t1\t", "10.5\t1\t", 1).encode(), (":4:", "frame 10.5")),
    "every track too short": (scene_text(walkers(n_frames=12)).encode(), ("no sample can be cut", "covers 12 step(s)")),
    "no one walks 1 m": (scene_text(walkers(speed=0.01)).encode(), ("no sample can be cut", "moves 1 m")),
}


@pytest.mark.parametrize("case", CORRUPT, ids=list(CORRUPT))
def test_a_corrupt_scene_file_is_one_error_naming_it(root: Path, tmp_path: Path, case: str) -> None:
    content, named = CORRUPT[case]
    bad = train_file(root)
    bad.write_bytes(content)
    before = sha256_of([root])
    out = tmp_path / "model.safetensors"
    assert_user_error(pretrain(root, out), bad, *named)
    assert_nothing_written(out)
    assert sha256_of([root]) == before
    with pytest.raises(DataError, match=named[-1].replace("(", r"\(").replace(")", r"\)")):  # the API says the same
        build_loaders(parse_data_spec(f"eth_ucy:{root}", fold="hotel"))


def test_the_error_names_the_physical_line_after_blanks_and_comments(tmp_path: Path) -> None:
    bad = tmp_path / "s.txt"
    bad.write_text("# frame ped x y\n\n" + scene_text(walkers(2)) + "\n20\t1\tx\t0\n")
    with pytest.raises(DataError, match=r"s\.txt:10: 'x' is not a number"):
        read_scene(bad)


def test_a_scene_path_that_is_a_folder(root: Path, tmp_path: Path) -> None:
    bad = train_file(root)
    bad.unlink()
    bad.mkdir()
    assert_user_error(pretrain(root, tmp_path / "m.safetensors"), bad, "is a folder")


def test_a_scene_file_that_is_a_named_pipe_does_not_hang(root: Path, tmp_path: Path) -> None:
    bad = make_fifo(train_file(root))
    with no_hang():
        outcome = pretrain(root, tmp_path / "m.safetensors")
    assert_user_error(outcome, bad, "not a regular file")


def test_a_missing_scene_file(root: Path, tmp_path: Path) -> None:
    missing = root / "val" / "crowds_zara01_val.txt"
    missing.unlink()
    assert_user_error(pretrain(root, tmp_path / "m.safetensors"), missing, "not found", "crowds_zara01")


def test_missing_folders(root: Path, tmp_path: Path) -> None:
    out = tmp_path / "m.safetensors"
    assert_user_error(pretrain(tmp_path / "nowhere", out), tmp_path / "nowhere", "not found")
    shutil.rmtree(root / "train")
    assert_user_error(pretrain(root, out), root / "train" / "crowds_zara01_train.txt", "not found")
    shutil.rmtree(root / "all_data")
    assert_user_error(pretrain(root, out), root, "no 'all_data' folder")
    assert_user_error(pretrain(train_file(root).parent.parent / "val" / "crowds_zara01_val.txt", out),
                      "is a file, not a folder")
    assert_nothing_written(out)


def test_a_held_out_scene_that_is_missing(root: Path, tmp_path: Path) -> None:
    (root / "all_data" / "biwi_hotel.txt").unlink()
    assert_user_error(pretrain(root, tmp_path / "m.safetensors"), "biwi_hotel", root / "all_data")


def test_evaluate_names_a_corrupt_test_file(root: Path) -> None:
    bad = root / "all_data" / "biwi_hotel.txt"
    bad.write_text(GOOD + "290\t7\t1e5000\t0\n")  # 1e5000 overflows to inf
    outcome = cli("motion", "evaluate", "--data", f"eth_ucy:{root}", "--fold", "hotel", "--no-cache")
    assert_user_error(outcome, bad, ":91:", "x is inf")


# well-formed oddities that must keep working (and the good baseline the cases above spoil) -----------------------
def test_the_clean_fixture_trains(root: Path, tmp_path: Path) -> None:
    out = tmp_path / "model.safetensors"
    outcome = pretrain(root, out, "--json")
    assert outcome.exit_code == 0, outcome.stderr
    assert '"n_train": 20' in outcome.stdout and out.is_file()


def test_rows_in_any_order_give_the_same_samples(tmp_path: Path) -> None:
    rows = walkers()
    shuffled = [rows[i] for i in np.random.default_rng(0).permutation(len(rows))]
    a = scene_samples(read_scene(_write(tmp_path / "sorted.txt", scene_text(rows))))
    b = scene_samples(read_scene(_write(tmp_path / "shuffled.txt", scene_text(shuffled))))
    assert len(a) == 20
    np.testing.assert_array_equal(a.traj, b.traj)
    np.testing.assert_array_equal(a.meta, b.meta)


def test_whole_numbers_written_as_floats_and_space_separated_columns(tmp_path: Path) -> None:
    text = "".join(f"{float(f)} {float(p)}   {x} {y}\n" for f, p, x, y in walkers())
    a = scene_samples(read_scene(_write(tmp_path / "floats.txt", text)))
    b = scene_samples(read_scene(_write(tmp_path / "tabs.txt", scene_text(walkers()))))
    np.testing.assert_array_equal(a.traj, b.traj)


def test_a_large_stride_that_leaves_a_split_empty_says_so(root: Path) -> None:
    late = [r for r in walkers() if r[1] != 1 or r[0] >= 50]  # pedestrian 1 joins at step 5
    late = [r for r in late if r[1] != 2]  # and walks alone: windows start at steps 5..9 only
    (root / "val" / "crowds_zara01_val.txt").write_text(scene_text(late))
    spec = parse_data_spec(f"eth_ucy:{root}", fold="hotel", stride=50)
    with pytest.raises(DataError, match="the val split has no samples at stride 50; use a smaller --stride"):
        load_splits(spec)
    assert len(load_splits(parse_data_spec(f"eth_ucy:{root}", fold="hotel"))["val"]) == 5


def test_the_shared_data_read_cleanly() -> None:
    """The published files hold no NaN, duplicate or fractional ids: refusing those refuses no real data."""
    if not (SHARED_ETH_UCY / "all_data").is_dir():
        pytest.skip(f"the shared ETH/UCY data are not at {SHARED_ETH_UCY}")
    files = sorted(SHARED_ETH_UCY.glob("*/*.txt"))
    assert len(files) >= 20
    for path in files:
        rows = read_scene(path)
        assert len(scene_samples(rows, stride=21)) > 0, path


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


# the sample cache -----------------------------------------------------------------------------------------------
def test_a_damaged_cache_entry_is_rebuilt_not_trusted(tmp_path: Path) -> None:
    spec = parse_data_spec("synthetic:100")
    cache = tmp_path / "cache"
    first = load_splits(spec, cache)
    entry = next(cache.glob("*-val.npz"))
    entry.write_bytes(entry.read_bytes()[:100])  # a truncated zip
    again = load_splits(spec, cache)
    np.testing.assert_array_equal(again["val"].traj, first["val"].traj)
    np.testing.assert_array_equal(load_splits(spec, cache)["val"].traj, first["val"].traj)  # rewritten


def test_an_unwritable_cache_folder_is_one_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    outcome = cli("motion", "evaluate", "--data", "synthetic:100", "--cache-dir", blocker / "cache")
    assert_user_error(outcome, blocker / "cache", "--no-cache")
    assert blocker.read_text() == "not a folder"
