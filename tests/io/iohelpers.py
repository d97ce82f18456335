"""Helpers shared by the I/O tests (a uniquely named module: tests/ folders have no __init__.py)."""

from __future__ import annotations

from pathlib import Path

import torch


def make_tensor(dtype: torch.dtype, shape: tuple[int, ...], seed: int = 0) -> torch.Tensor:
    """A deterministic tensor of any supported dtype."""
    gen = torch.Generator().manual_seed(seed)
    if dtype == torch.bool:
        return torch.rand(shape, generator=gen) > 0.5
    if dtype.is_floating_point:
        return (torch.randn(shape, generator=gen) * 3).to(dtype)
    return torch.randint(0, 100, shape, generator=gen).to(dtype)


def assert_same(a: torch.Tensor, b: torch.Tensor) -> None:
    """Bit-exact equality (works for float8, whose comparisons torch may lack)."""
    assert a.dtype == b.dtype and a.shape == b.shape
    assert torch.equal(a.contiguous().reshape(-1).view(torch.uint8), b.contiguous().reshape(-1).view(torch.uint8))


def leftovers(folder: Path) -> list[str]:
    """Hidden temp entries a writer may have left in ``folder``."""
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


def user_metadata(meta: dict[str, str]) -> dict[str, str]:
    """A file's metadata without the writer's ownership stamp."""
    from mergekit_dpt.io.ownership import STAMP_KEY

    return {k: v for k, v in meta.items() if k != STAMP_KEY}
