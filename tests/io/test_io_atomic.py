"""Atomic output: failures and interrupts leave no trace; inputs are never overwritten."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest
import torch

from mergekit_dpt.errors import OutputError
from mergekit_dpt.io import CheckpointWriter, TensorInfo, open_checkpoint, save_file
from tests.io.iohelpers import leftovers

TENSORS = {f"t{i}": torch.full((64,), float(i)) for i in range(6)}
SPECS = [TensorInfo.of(n, t) for n, t in TENSORS.items()]


def failing_pwrite(monkeypatch: pytest.MonkeyPatch, after: int) -> list[int]:
    """Make ``os.pwrite`` fail with ENOSPC after ``after`` successful calls."""
    calls: list[int] = []
    real = os.pwrite

    def pwrite(fd: int, data: bytes, offset: int) -> int:
        calls.append(offset)
        if len(calls) > after:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(fd, data, offset)

    monkeypatch.setattr(os, "pwrite", pwrite)
    return calls


@pytest.mark.parametrize("after", [0, 3, 6])  # 6: every tensor written, the header write fails
@pytest.mark.parametrize("target", ["out.safetensors", "outdir"])
def test_disk_full_mid_write_leaves_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, after: int, target: str
) -> None:
    failing_pwrite(monkeypatch, after)
    with pytest.raises(OutputError, match="No space left on device"):
        save_file(TENSORS, tmp_path / target, max_shard_size=1000 if target == "outdir" else None)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("target", ["out.safetensors", "outdir"])
def test_disk_full_keeps_the_old_target(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, target: str) -> None:
    path = tmp_path / target
    save_file({"old": torch.ones(3)}, path)
    file = path if target.endswith(".safetensors") else path / "model.safetensors"
    before = file.read_bytes()
    failing_pwrite(monkeypatch, 2)
    with pytest.raises(OutputError):
        save_file(TENSORS, path)
    assert file.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [target]


@pytest.mark.parametrize("target", ["out.safetensors", "outdir"])
def test_keyboard_interrupt_inside_with_aborts(tmp_path: Path, target: str) -> None:
    path = tmp_path / target
    save_file({"old": torch.ones(3)}, path)
    file = path if target.endswith(".safetensors") else path / "model.safetensors"
    before = file.read_bytes()
    with pytest.raises(KeyboardInterrupt), CheckpointWriter(path, SPECS) as writer:
        writer.write("t0", TENSORS["t0"])
        raise KeyboardInterrupt
    assert file.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [target]
    with open_checkpoint(path) as ckpt:
        assert ckpt.keys() == ["old"]


def test_abort_removes_parent_folders_it_created(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError), CheckpointWriter(tmp_path / "a" / "b" / "x.safetensors", SPECS):
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_protect_refuses_an_input_before_writing(tmp_path: Path) -> None:
    path = tmp_path / "base.safetensors"
    save_file({"w": torch.ones(2)}, path)
    before = path.read_bytes()
    with open_checkpoint(path) as ckpt, pytest.raises(OutputError, match="would overwrite the input"):
        save_file({"w": ckpt.get_tensor("w") * 2}, path, protect=ckpt.files)
    link = tmp_path / "link.safetensors"
    link.symlink_to(path)
    with pytest.raises(OutputError, match="would overwrite the input"):
        save_file({"w": torch.zeros(2)}, link, protect=[path])
    hard = tmp_path / "hard.safetensors"
    os.link(path, hard)
    with pytest.raises(OutputError, match="would overwrite the input"):
        save_file({"w": torch.zeros(2)}, hard, protect=[path])
    assert path.read_bytes() == before and leftovers(tmp_path) == []


def test_protect_covers_folders_both_ways(tmp_path: Path) -> None:
    base = tmp_path / "base"
    save_file({"w": torch.ones(2)}, base)
    with pytest.raises(OutputError, match="would overwrite the input"):
        save_file({"w": torch.ones(2)}, base / "merged.safetensors", protect=[base])
    with pytest.raises(OutputError, match="would overwrite the input"):
        save_file({"w": torch.ones(2)}, base, protect=[base / "model.safetensors"])
    with pytest.raises(OutputError, match="would overwrite the input"):
        save_file({"w": torch.ones(2)}, tmp_path, protect=[base / "model.safetensors"])
    save_file({"w": torch.ones(2)}, tmp_path / "elsewhere.safetensors", protect=[base])
    assert sorted(p.name for p in base.iterdir()) == ["model.safetensors"]


def test_commit_fsyncs_every_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    synced: list[int] = []
    real = os.fsync

    def fsync(fd: int) -> None:
        synced.append(fd)
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    save_file(TENSORS, tmp_path / "out", max_shard_size=600)
    assert len(synced) >= 6  # 3 shards, the index, the temp folder, the parent folder
    assert leftovers(tmp_path) == []
