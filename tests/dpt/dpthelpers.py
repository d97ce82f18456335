"""A tiny two-trunk-layer model with three synthetic regression tasks, for the DPT tests."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

Batch = tuple[torch.Tensor, torch.Tensor]


class TinyNet(nn.Module):
    """A shared trunk and one head per task (``head_a``, ``head_b``, ``head_c``)."""

    def __init__(self, d_in: int = 6, width: int = 12, dropout: float = 0.0, seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.trunk = nn.Sequential(
            nn.Linear(d_in, width), nn.Tanh(), nn.Dropout(dropout), nn.Linear(width, width), nn.Tanh()
        )
        self.head_a = nn.Linear(width, 1)
        self.head_b = nn.Linear(width, 1)
        self.head_c = nn.Linear(width, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.trunk(x)


def targets(x: torch.Tensor) -> torch.Tensor:
    """(n, 3): the three tasks' targets."""
    return torch.stack([x[:, 0] + 0.5 * x[:, 1], torch.sin(2 * x[:, 2]), x[:, 3] * x[:, 4]], dim=1)


def _loss(column: int) -> Callable[[nn.Module, Any], torch.Tensor]:
    def loss(model: nn.Module, batch: Batch) -> torch.Tensor:
        x, y = batch
        head = getattr(model, f"head_{'abc'[column]}")
        return ((head(model(x)).squeeze(-1) - y[:, column]) ** 2).mean()

    loss.__name__ = f"loss_{'abc'[column]}"
    return loss


loss_a, loss_b, loss_c = _loss(0), _loss(1), _loss(2)
TASKS2 = {"a": loss_a, "b": loss_b}
TASKS3 = {"a": loss_a, "b": loss_b, "c": loss_c}


def make_batches(n_batches: int = 4, batch: int = 16, d_in: int = 6, seed: int = 1) -> list[Batch]:
    gen = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n_batches):
        x = torch.randn(batch, d_in, generator=gen)
        out.append((x, targets(x)))
    return out


def dataset(n: int = 64, d_in: int = 6, seed: int = 1) -> torch.utils.data.TensorDataset:
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(n, d_in, generator=gen)
    return torch.utils.data.TensorDataset(x, targets(x))


def bits_equal(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Bit-for-bit equality (distinguishes -0.0 from 0.0, compares NaN payloads)."""
    return a.dtype == b.dtype and a.shape == b.shape and torch.equal(a.view(torch.int32), b.view(torch.int32))


def torchrun(script: str, args: list[str], cwd: Path, attempts: int = 3) -> None:
    """Launch ``script`` under ``torchrun --standalone --nproc_per_node=2`` (gloo, one thread per rank).

    Only a failed launch (rendezvous, sockets on a loaded machine) is retried; a finished run is never
    rerun, since its results are compared bit for bit."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[2]), "OMP_NUM_THREADS": "1"}
    if sys.platform.startswith("linux"):
        env.setdefault("GLOO_SOCKET_IFNAME", "lo")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", script, *args]
    failures = []
    for _ in range(attempts):
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240, cwd=cwd)
        if proc.returncode == 0:
            return
        failures.append(f"exit {proc.returncode}:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")
    raise AssertionError("torchrun failed every time:\n" + "\n----\n".join(failures))
