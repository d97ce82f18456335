"""Fixtures of the adversarial suite: a small base and two fine-tunes, written by the toolkit."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mergekit_dpt.io import save_file
from tests.helpers import one_torch_thread  # noqa: F401  (applies to this folder)


@pytest.fixture
def trio(tmp_path: Path) -> tuple[Path, Path, Path]:
    """base, plan and pred .safetensors in tmp_path/in (values around 1, float32)."""
    folder = tmp_path / "in"
    folder.mkdir()
    gen = torch.Generator().manual_seed(0)
    base = {f"layers.{i}.w": torch.randn(16, 16, generator=gen) for i in range(3)}
    base["head.w"] = torch.randn(4, 16, generator=gen)
    paths = []
    for name, scale in (("base", 0.0), ("plan", 0.01), ("pred", -0.02)):
        tensors = {k: v + scale * torch.randn(v.shape, generator=gen) for k, v in base.items()}
        save_file(tensors, folder / f"{name}.safetensors")
        paths.append(folder / f"{name}.safetensors")
    return paths[0], paths[1], paths[2]
