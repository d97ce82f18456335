"""PyTorch files: a corrupt pickle is called corrupt, a pickle carrying code is called unsafe, and
neither is ever executed; Lightning-style nesting of a valid state dict works."""

from __future__ import annotations

import collections
from pathlib import Path

import pytest
import torch

from mergekit_dpt.errors import CheckpointError, UnsafeCheckpointError
from mergekit_dpt.io import open_checkpoint
from mergekit_dpt.io.pickles import scan_checkpoint
from tests.adversarial.contract import assert_no_traceback, cli
from tests.adversarial.hostile import (
    Good,
    Reduce,
    assert_refused_everywhere,
    good_inputs,
    legacy_pt,
    model_tensors,
    plain_pickle,
    random_bytes,
    torch_zip_with_pickle,
)

CORRUPT = "is corrupt or truncated"
UNSAFE = "refused to load"


@pytest.fixture
def good(tmp_path: Path) -> Good:
    return good_inputs(tmp_path / "good")


def _corrupt_zip(path: Path) -> Path:
    return torch_zip_with_pickle(path, random_bytes(300, seed=1))


def _corrupt_legacy(path: Path) -> Path:
    legacy_pt(path, model_tensors(1))
    raw = path.read_bytes()
    path.write_bytes(raw[:2] + random_bytes(len(raw) - 2, seed=2))  # keeps the pickle protocol byte
    return path


def _truncated_legacy(path: Path) -> Path:
    legacy_pt(path, model_tensors(1))
    path.write_bytes(path.read_bytes()[:200])
    return path


def _truncated_zip(path: Path) -> Path:
    torch.save(model_tensors(1), path)
    path.write_bytes(path.read_bytes()[:400])
    return path


def _zip_pickle_cut(path: Path) -> Path:
    torch.save(model_tensors(1), path.with_suffix(".src"))
    import zipfile

    with zipfile.ZipFile(path.with_suffix(".src")) as archive:
        pkl = next(n for n in archive.namelist() if n.endswith("/data.pkl"))
        cut = archive.read(pkl)[:-10]
    path.with_suffix(".src").unlink()
    return torch_zip_with_pickle(path, cut)


CORRUPT_CASES = {
    "zip with random data.pkl": ("bad.bin", _corrupt_zip),
    "legacy with random body": ("bad.pt", _corrupt_legacy),
    "legacy truncated": ("bad.pt", _truncated_legacy),
    "zip truncated": ("bad.pt", _truncated_zip),
    "zip with a cut data.pkl": ("bad.bin", _zip_pickle_cut),
}


@pytest.mark.parametrize("case", list(CORRUPT_CASES))
def test_corrupt_torch_file_is_corrupt_not_unsafe(tmp_path: Path, good: Good, case: str) -> None:
    name, build = CORRUPT_CASES[case]
    bad = build(tmp_path / name)
    with pytest.raises(CheckpointError) as caught:
        open_checkpoint(bad)
    assert not isinstance(caught.value, UnsafeCheckpointError), caught.value
    message = str(caught.value)
    assert str(bad) in message and CORRUPT in message and "copy or download it again" in message
    assert "trust its source" not in message and "arbitrary code" not in message
    assert_refused_everywhere(bad, good, tmp_path, bad, CORRUPT)


def _containers(marker: Path) -> dict[str, object]:
    evil = Reduce(marker)
    return {
        "dict": {"w": torch.ones(2), "x": evil},
        "list": {"w": torch.ones(2), "x": [1, evil]},
        "OrderedDict": collections.OrderedDict(w=torch.ones(2), x=evil),
        "nested OrderedDict": {"w": torch.ones(2), "x": collections.OrderedDict(y=evil)},
        "tuple": {"w": torch.ones(2), "x": (evil,)},
        "Lightning state_dict": {"state_dict": {"w": torch.ones(2), "x": evil}, "epoch": 3},
        "Lightning hparams": {"state_dict": {"w": torch.ones(2)}, "hyper_parameters": {"x": evil}},
        "top level": evil,
    }


@pytest.mark.parametrize("how", ["zip", "legacy", "plain pickle"])
@pytest.mark.parametrize("container", list(_containers(Path("x"))))
def test_reduce_pickle_is_unsafe_in_every_container(tmp_path: Path, container: str, how: str) -> None:
    marker = tmp_path / "pwned"
    obj = _containers(marker)[container]
    path = tmp_path / "evil.pt"
    if how == "zip":
        torch.save(obj, path)
    elif how == "legacy":
        legacy_pt(path, obj)
    else:
        plain_pickle(path, obj)
    with pytest.raises(UnsafeCheckpointError) as caught:
        open_checkpoint(path)
    assert str(path) in str(caught.value) and UNSAFE in str(caught.value)
    assert "system" in str(caught.value)  # names the object it would have imported (posix.system)
    assert not marker.exists()


def test_reduce_pickle_through_every_command(tmp_path: Path, good: Good) -> None:
    marker = tmp_path / "pwned"
    bad = tmp_path / "evil.pt"
    torch.save(_containers(marker)["Lightning state_dict"], bad)
    assert_refused_everywhere(bad, good, tmp_path, bad, UNSAFE, "arbitrary code")
    assert not marker.exists()


def test_pickled_module_is_still_unsafe_and_named(tmp_path: Path) -> None:
    path = tmp_path / "module.bin"
    torch.save(torch.nn.Linear(2, 2), path)
    with pytest.raises(UnsafeCheckpointError, match=r"torch\.nn\.modules\.linear\.Linear"):
        open_checkpoint(path)


@pytest.mark.parametrize("nest", ["state_dict", "model"])
@pytest.mark.parametrize("how", ["zip", "legacy"])
def test_valid_lightning_nesting_works_everywhere(tmp_path: Path, good: Good, nest: str, how: str) -> None:
    path = tmp_path / "lightning.ckpt"
    obj = {nest: collections.OrderedDict(model_tensors(1)), "epoch": 7, "optimizer_states": [{"lr": 0.1}],
           "hyper_parameters": {"width": 4, "name": "m"}}
    torch.save(obj, path) if how == "zip" else legacy_pt(path, obj)
    with open_checkpoint(path) as ckpt:
        assert ckpt.keys() == sorted(model_tensors(1))
        assert torch.equal(ckpt.get_tensor("head.b"), model_tensors(1)["head.b"])
    for args in (["inspect", path],
                 ["analyze", "--base", good.base, path, good.other, "--k", "10", "-q"],
                 ["merge", "--method", "task_arithmetic", "--base", good.base, path, "-o", tmp_path / "o.safetensors",
                  "-q"]):
        outcome = cli(*args)
        assert outcome.exit_code == 0, (args[0], outcome.stderr)
        assert_no_traceback(outcome)


def test_scan_reads_opcodes_without_running_them(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    torch.save({"x": Reduce(marker)}, tmp_path / "evil.pt")
    scan = scan_checkpoint(tmp_path / "evil.pt", is_zip=True)
    assert scan.error is None and "posix.system" in scan.imports
    torch.save(model_tensors(0), tmp_path / "ok.pt")
    clean = scan_checkpoint(tmp_path / "ok.pt", is_zip=True)
    assert clean.error is None and "torch._utils._rebuild_tensor_v2" in clean.imports
    assert scan_checkpoint(_corrupt_zip(tmp_path / "bad.bin"), is_zip=True).error is not None
    assert not marker.exists()
