"""Small builders shared by the tests (no test hooks in shipped code)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from mergekit_dpt.io import save_file


def write(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> Path:
    save_file(tensors, path, metadata)
    return path


def random_model(seed: int, shapes: dict[str, tuple[int, ...]] | None = None, *, num_layers: int = 2,
                 width: int = 16, embed_width: int = 8) -> dict[str, torch.Tensor]:
    """A small seeded model: ``shapes``, or embeddings, ``num_layers`` blocks (attention and norm) and a head.

    The one builder of the tests (``tests.merge.mergehelpers.random_model`` only changes the defaults)."""
    gen = torch.Generator().manual_seed(seed)
    if shapes is None:
        shapes = {"embed.weight": (20, embed_width)}
        for i in range(num_layers):
            shapes[f"layers.{i}.attn.weight"] = (width, width)
            shapes[f"layers.{i}.norm.weight"] = (width,)
        shapes["head.weight"] = (4, width)
    return {k: torch.randn(s, generator=gen) for k, s in shapes.items()}


def perturb(model: dict[str, torch.Tensor], seed: int, scale: float = 0.01) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return {k: v + scale * torch.randn(v.shape, generator=gen) if v.is_floating_point() else v.clone()
            for k, v in model.items()}


@pytest.fixture(autouse=True)
def one_torch_thread() -> Iterator[None]:
    """One intra-op torch thread, restored afterwards: tiny models train several times faster so on a
    shared 2-core machine. A folder's conftest.py imports it to apply it to that folder."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
