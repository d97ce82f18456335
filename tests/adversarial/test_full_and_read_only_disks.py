"""A full disk and a read-only file system: exit 1 naming the target, nothing left behind.

Uses a small tmpfs mounted for the test (root only; skipped where mounting is not allowed).
"""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from mergekit_dpt.io import save_file
from tests.adversarial.contract import assert_user_error, cli, sha256_of, temp_leftovers


def _mount(point: Path, options: str) -> bool:
    point.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(point)], capture_output=True)
    return done.returncode == 0


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    point = tmp_path / "disk"
    if not _mount(point, "size=256k"):
        pytest.skip("cannot mount a tmpfs here")
    yield point
    subprocess.run(["umount", str(point)], check=False)


def test_a_full_disk_is_an_error_and_leaves_nothing(trio: tuple[Path, Path, Path], small_disk: Path,
                                                   tmp_path: Path) -> None:
    gen = torch.Generator().manual_seed(0)
    big = {f"w{i}": torch.randn(128, 128, generator=gen) for i in range(4)}  # 256 KiB of data: cannot fit
    base = tmp_path / "base.safetensors"
    save_file(big, base)
    save_file({k: v + 1 for k, v in big.items()}, tmp_path / "ft.safetensors")
    before = sha256_of([base, tmp_path / "ft.safetensors"])
    target = small_disk / "merged.safetensors"
    line = assert_user_error(cli("merge", "--method", "task_arithmetic", "--base", base, tmp_path / "ft.safetensors",
                                 "-o", target), target)
    assert "space" in line.lower()
    assert list(small_disk.iterdir()) == [] and sha256_of([base, tmp_path / "ft.safetensors"]) == before


def test_a_read_only_file_system_is_an_error(trio: tuple[Path, Path, Path], tmp_path: Path) -> None:
    point = tmp_path / "ro"
    if not _mount(point, "size=64k,ro"):
        pytest.skip("cannot mount a tmpfs here")
    try:
        base, plan, _ = trio
        target = point / "merged.safetensors"
        assert_user_error(cli("merge", "--method", "task_arithmetic", "--base", base, plan, "-o", target), target)
        assert temp_leftovers(point) == []
    finally:
        subprocess.run(["umount", str(point)], check=False)
