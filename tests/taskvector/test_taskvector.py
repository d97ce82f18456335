"""TaskVector: arithmetic, strict keys, dtype handling, apply_to, save/load, extract metadata."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mergekit_dpt.errors import KeyMismatchError, ShapeMismatchError
from mergekit_dpt.io import open_checkpoint
from mergekit_dpt.provenance import read_provenance
from mergekit_dpt.taskvector import TaskVector
from tests.helpers import write

BASE = {"w": torch.tensor([1.0, -2.0, 0.5]), "bn.num_batches_tracked": torch.tensor(100), "h": torch.ones(2)}
FT1 = {"w": torch.tensor([1.5, -2.0, 0.0]), "bn.num_batches_tracked": torch.tensor(150), "h": torch.ones(2) * 3}
FT2 = {"w": torch.tensor([0.0, -1.0, 0.5]), "bn.num_batches_tracked": torch.tensor(130), "h": torch.ones(2)}


def test_extract_and_arithmetic() -> None:
    t1 = TaskVector.from_state_dicts(BASE, FT1)
    t2 = TaskVector.from_state_dicts(BASE, FT2)
    assert t1.keys() == ("h", "w")  # integer buffers are not part of a task vector
    assert t1["w"].tolist() == [0.5, 0.0, -0.5]
    assert (t1 + t2)["w"].tolist() == [-0.5, 1.0, -0.5]
    assert (t1 - t2)["w"].tolist() == [1.5, -1.0, -0.5]
    assert (-t1)["w"].tolist() == [-0.5, 0.0, 0.5]
    assert (2 * t1)["h"].tolist() == [4.0, 4.0] == (t1 * 2)["h"].tolist()
    assert sum([t1, t2])["w"].tolist() == [-0.5, 1.0, -0.5]
    merged = (0.5 * (t1 + t2)).apply_to(BASE)
    assert merged["w"].tolist() == [0.75, -1.5, 0.25]
    assert merged["bn.num_batches_tracked"].item() == 100 and merged["bn.num_batches_tracked"].dtype == torch.int64
    assert set(merged) == set(BASE)


def test_immutable_and_inputs_untouched() -> None:
    before = {k: v.clone() for k, v in FT1.items()}
    t1 = TaskVector.from_state_dicts(BASE, FT1)
    t1["w"].add_(100)  # a fresh tensor each time
    assert t1["w"].tolist() == [0.5, 0.0, -0.5]
    assert all(torch.equal(before[k], FT1[k]) for k in FT1)
    with pytest.raises(AttributeError):
        t1.foo = 1  # type: ignore[attr-defined]


def test_key_and_shape_mismatch() -> None:
    with pytest.raises(KeyMismatchError) as info:
        TaskVector.from_state_dicts(BASE, {"w": FT1["w"], "extra": torch.ones(1)})
    assert info.value.missing == ("bn.num_batches_tracked", "h") and info.value.unexpected == ("extra",)
    assert "missing from" in str(info.value)
    with pytest.raises(ShapeMismatchError, match="'w'"):
        TaskVector.from_state_dicts(BASE, {**FT1, "w": torch.ones(4)})
    t = TaskVector.from_dict({"w": torch.ones(3)})
    with pytest.raises(KeyMismatchError):
        _ = t + TaskVector.from_dict({"v": torch.ones(3)})


def test_mixed_dtypes_compute_in_float32_and_float64_stays() -> None:
    base = {"a": torch.tensor([1.0, 2.0], dtype=torch.bfloat16), "b": torch.tensor([1.0], dtype=torch.float64)}
    ft = {"a": torch.tensor([1.5, 2.0], dtype=torch.bfloat16), "b": torch.tensor([1.25], dtype=torch.float64)}
    t = TaskVector.from_state_dicts(base, ft)
    assert t["a"].dtype == torch.float32 and t["a"].tolist() == [0.5, 0.0]
    assert t["b"].dtype == torch.float64
    assert t.apply_to(base)["a"].dtype == torch.bfloat16


def test_save_load_round_trip(tmp_path: Path) -> None:
    t = TaskVector.from_state_dicts(BASE, FT1)
    t.save(tmp_path / "tau.safetensors")
    back = TaskVector.load(tmp_path / "tau.safetensors")
    assert back.keys() == t.keys() and all(torch.equal(back[k], t[k]) for k in t.keys())


def test_from_checkpoints_and_extract_metadata(tmp_path: Path) -> None:
    from mergekit_dpt.taskvector.extract import extract

    b = write(tmp_path / "base.safetensors", BASE, {"mergekit_dpt.groups": '[["all", "."]]'})
    f = write(tmp_path / "ft.safetensors", FT1)
    tv = TaskVector.from_checkpoints(b, f)
    assert tv["w"].tolist() == [0.5, 0.0, -0.5]
    summary = extract(b, f, tmp_path / "tau.safetensors")
    assert summary.tensors == 2 and summary.num_params == 5
    with open_checkpoint(tmp_path / "tau.safetensors") as ckpt:
        record = read_provenance(ckpt.metadata())
        assert record["kind"] == "task_vector"
        assert record["base"]["num_params"] == 6 and record["base"]["name"] == "base.safetensors"
        assert ckpt.metadata()["mergekit_dpt.groups"] == '[["all", "."]]'
        assert ckpt.keys() == ["h", "w"]
