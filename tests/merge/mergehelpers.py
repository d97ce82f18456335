"""Shared data for the merge tests: the merge-methods.md section 11 vectors and small builders."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch

from mergekit_dpt.io import open_checkpoint
from mergekit_dpt.merge import merge
from tests import helpers
from tests.helpers import perturb, write

__all__ = [
    "TAUS",
    "THETA0",
    "checkpoint_set",
    "close",
    "merged_w",
    "perturb",
    "random_model",
    "same",
    "vectors",
    "write",
]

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


def random_model(seed: int, num_layers: int = 3, width: int = 16) -> dict[str, torch.Tensor]:
    """The merge tests' model: :func:`tests.helpers.random_model` with three blocks and embeddings as wide."""
    return helpers.random_model(seed, num_layers=num_layers, width=width, embed_width=width)


def checkpoint_set(folder: Path, seed: int = 0, **kwargs: Any) -> tuple[Path, Path, Path]:
    """base, plan and pred safetensors files of a small random model."""
    base = random_model(seed, **kwargs)
    return (write(folder / "base.safetensors", base), write(folder / "plan.safetensors", perturb(base, 1)),
            write(folder / "pred.safetensors", perturb(base, 2)))


def same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], atol: float = 0.0) -> bool:
    """The same keys and values (equal, or within ``atol`` absolutely)."""
    if a.keys() != b.keys():
        return False
    if atol == 0:
        return all(torch.equal(a[k], b[k]) for k in a)
    return all(torch.allclose(a[k], b[k], atol=atol, rtol=0) for k in a)


def close(a: list[float], b: list[float], atol: float = 1e-6) -> bool:
    return torch.allclose(torch.tensor(a, dtype=torch.float64), torch.tensor(b, dtype=torch.float64), atol=atol)


def read_state(path: Path) -> dict[str, torch.Tensor]:
    """Every tensor of a checkpoint (file or folder), in memory."""
    with open_checkpoint(path) as ckpt:
        return {k: ckpt.get_tensor(k) for k in ckpt.keys()}


def slerp64(t: float, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """SLERP's closed form in float64 over the flattened tensors, linear when nearly colinear (mergekit's 0.9995)."""
    a64, b64 = a.double().reshape(-1), b.double().reshape(-1)
    cos = float(a64 @ b64 / (a64.norm() * b64.norm()))
    if abs(cos) > 0.9995:
        return ((1 - t) * a64 + t * b64).reshape(a.shape)
    omega = math.acos(cos)
    return ((math.sin((1 - t) * omega) * a64 + math.sin(t * omega) * b64) / math.sin(omega)).reshape(a.shape)
