"""Tensors written in parts and patched in place, write-back while writing, ranges read into buffers."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from mergekit_dpt.errors import OutputError, ParameterError
from mergekit_dpt.io import CheckpointWriter, TensorInfo, open_checkpoint, save_file
from mergekit_dpt.io import writeback as wb
from tests.io.iohelpers import leftovers, make_tensor

TENSORS = {"a": make_tensor(torch.float32, (30, 7), 1), "b": make_tensor(torch.bfloat16, (50,), 2),
           "c": make_tensor(torch.int64, (3, 3), 3)}


def _specs() -> list[TensorInfo]:
    return [TensorInfo.of(k, v) for k, v in TENSORS.items()]


@pytest.mark.parametrize("mode", ["fadvise", "fdatasync", "0"])
def test_parts_in_any_order_give_the_bytes_of_whole_tensors(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, mode: str,
) -> None:
    monkeypatch.setenv("MERGEKIT_DPT_WRITEBACK", mode)
    monkeypatch.setattr(wb, "STEP", 64)  # a write-back request every 64 bytes
    whole = save_file(TENSORS, tmp_path / "whole.safetensors")[0]
    with CheckpointWriter(tmp_path / "parts.safetensors", _specs(), max_shard_size=None) as writer:
        flat = TENSORS["a"].reshape(-1)
        for start in (150, 0, 100, 50):  # disjoint, out of order
            writer.write_part("a", flat[start:start + 50 if start < 150 else 210], start)
        writer.write_part("b", TENSORS["b"][20:], 20)
        writer.write_part("b", TENSORS["b"][:20], 0)
        writer.write("c", TENSORS["c"])
        requests = sum(s.writeback.requests for s in writer._shards)
    assert (tmp_path / "parts.safetensors").read_bytes() == whole.read_bytes()
    assert (requests > 3) is (mode != "0")


def test_a_tensor_left_incomplete_or_overfilled_is_refused(tmp_path: Path) -> None:
    target = tmp_path / "x.safetensors"
    with pytest.raises(OutputError, match="never written"), CheckpointWriter(target, _specs()) as writer:
        writer.write_part("a", TENSORS["a"].reshape(-1)[:100], 0)
        writer.write("b", TENSORS["b"])
        writer.write("c", TENSORS["c"])
    assert not target.exists() and leftovers(tmp_path) == []
    with pytest.raises(ParameterError, match="does not fit"), CheckpointWriter(target, _specs()) as writer:
        writer.write_part("a", TENSORS["a"].reshape(-1)[:100], 150)  # past the end
    with pytest.raises(ParameterError, match="does not fit"), CheckpointWriter(target, _specs()) as writer:
        writer.write_part("b", TENSORS["b"].float(), 0)  # wrong dtype
    assert not target.exists() and leftovers(tmp_path) == []


def test_patch_overwrites_single_entries_in_every_shard(tmp_path: Path) -> None:
    specs = [TensorInfo("x", (40,), torch.float32), TensorInfo("y", (40,), torch.float32)]
    x, y = torch.arange(40.0), -torch.arange(40.0)
    with CheckpointWriter(tmp_path / "out", specs, max_shard_size=200) as writer:
        writer.write_part("x", x[:25], 0)
        writer.write_part("x", x[25:], 25)
        writer.write("y", y)
        writer.patch("x", torch.tensor([0, 39, 7]), torch.tensor([-0.0, 100.0, 0.5]))
        writer.patch("y", torch.tensor([3]), torch.tensor([9.0]))
        with pytest.raises(ParameterError, match="does not fit"):
            writer.patch("y", torch.tensor([40]), torch.tensor([1.0]))
    assert len(writer.files) == 3  # two shards and the index
    with open_checkpoint(tmp_path / "out") as ckpt:
        got_x, got_y = ckpt.get_tensor("x"), ckpt.get_tensor("y")
    want_x, want_y = x.clone(), y.clone()
    want_x[[0, 39, 7]] = torch.tensor([-0.0, 100.0, 0.5])
    want_y[3] = 9.0
    assert torch.equal(got_x.view(torch.int32), want_x.view(torch.int32))  # -0.0 kept bit for bit
    assert torch.equal(got_y, want_y)


def test_patch_needs_a_written_tensor(tmp_path: Path) -> None:
    with pytest.raises(ParameterError, match="before it is patched"), \
            CheckpointWriter(tmp_path / "p.safetensors", _specs()) as writer:
        writer.write_part("a", TENSORS["a"].reshape(-1)[:10], 0)
        writer.patch("a", torch.tensor([1]), torch.tensor([1.0]))
    assert leftovers(tmp_path) == []


def test_writeback_mode_falls_back_and_ignores_unknown_values(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MERGEKIT_DPT_WRITEBACK", "nonsense")
    assert wb.writeback_mode() == "0"
    monkeypatch.setenv("MERGEKIT_DPT_WRITEBACK", "fadvise")
    assert wb.Writeback().mode == ("fadvise" if hasattr(os, "posix_fadvise") else "fdatasync")
    monkeypatch.delenv("MERGEKIT_DPT_WRITEBACK")
    assert wb.Writeback().mode == "0"


@pytest.mark.parametrize("suffix", ["safetensors", "pt"])
def test_read_range_into_a_buffer_equals_read_range(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"m.{suffix}"
    if suffix == "pt":
        torch.save(dict(TENSORS), path)
    else:
        save_file(TENSORS, path)
    buffer = torch.full((64,), -1.0)
    with open_checkpoint(path) as ckpt:
        for start, stop in ((0, 64), (17, 60), (209, 210), (5, 5)):
            view = ckpt.read_range("a", start, stop, out=buffer)
            assert view.data_ptr() == buffer.data_ptr() or start == stop
            assert torch.equal(view, TENSORS["a"].reshape(-1)[start:stop])
        with pytest.raises(ParameterError, match="at least"):
            ckpt.read_range("a", 0, 100, out=buffer)  # the buffer is too small
        with pytest.raises(ParameterError, match="out="):
            ckpt.read_range("b", 0, 10, out=buffer)  # bf16 tensor, float32 buffer
        assert torch.equal(ckpt.read_range("a", 100, 150, out=torch.empty(50)), TENSORS["a"].reshape(-1)[100:150])
