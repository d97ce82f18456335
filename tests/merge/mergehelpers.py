"""Shared data for the merge tests: the merge-methods.md section 11 vectors and small builders."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from mergekit_dpt.io import save_file
from mergekit_dpt.merge import merge

THETA0 = [1.0, -2.0, 0.5, 0.0, 3.0, -1.0]
TAUS = [
    [0.75, -0.25, 0.0, 1.0, -0.125, 0.5],
    [-0.75, 0.375, 0.25, 0.5, 0.0, -0.875],
    [0.25, 0.125, -1.0, 0.25, 0.5, 0.5],
]


def vectors(taus: list[list[float]] | None = None, theta0: list[float] | None = None) -> tuple[dict, list[dict]]:
    """(base, fine-tuned models) as one-key state dicts ``{"w": ...}``."""
    base = torch.tensor(theta0 or THETA0)
    return {"w": base}, [{"w": base + torch.tensor(t)} for t in (taus or TAUS)]


def merged_w(method: str, taus: list[list[float]] | None = None, theta0: list[float] | None = None,
             **params: Any) -> list[float]:
    base, fts = vectors(taus, theta0)
    return merge(method, base, fts, **params)["w"].tolist()


def write(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> Path:
    save_file(tensors, path, metadata)
    return path


def random_model(seed: int, num_layers: int = 3, width: int = 16) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    model = {"embed.weight": torch.randn(20, width, generator=gen)}
    for i in range(num_layers):
        model[f"layers.{i}.attn.weight"] = torch.randn(width, width, generator=gen)
        model[f"layers.{i}.norm.weight"] = torch.randn(width, generator=gen)
    model["head.weight"] = torch.randn(4, width, generator=gen)
    return model


def perturb(model: dict[str, torch.Tensor], seed: int, scale: float = 0.01) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return {k: v + scale * torch.randn(v.shape, generator=gen) if v.is_floating_point() else v.clone()
            for k, v in model.items()}


def checkpoint_set(folder: Path, seed: int = 0, **kwargs: Any) -> tuple[Path, Path, Path]:
    """base, plan and pred safetensors files of a small random model."""
    base = random_model(seed, **kwargs)
    return (write(folder / "base.safetensors", base), write(folder / "plan.safetensors", perturb(base, 1)),
            write(folder / "pred.safetensors", perturb(base, 2)))


def close(a: list[float], b: list[float], atol: float = 1e-6) -> bool:
    return torch.allclose(torch.tensor(a, dtype=torch.float64), torch.tensor(b, dtype=torch.float64), atol=atol)
