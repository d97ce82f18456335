"""What a merge method sees of one parameter tensor: :class:`TaskTensor` and :class:`TensorStats`.

A method is ``combine(base, deltas, weights, params, stats) -> merged delta`` on plain tensors (see
:mod:`.registry`). The engine owns everything around it: it reads theta_0 and every task's delta,
restricts each delta to its DPT mask, runs the method's per-task ``prepare`` step (DARE's drop,
T-Switch's binarisation), trims each delta to its top-K selection when the method asked for one,
and afterwards adds theta_0, casts and writes. :class:`TensorStats` carries the whole-model
statistics the method asked for, for this tensor, as plain data.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

import torch


def seed_for(seed: int, key: str, task: int, salt: str = "") -> int:
    """A 63-bit generator seed derived from (seed, tensor name, task index, salt).

    Skipping or reordering tensors changes no other tensor's draws.
    """
    digest = hashlib.blake2b(f"{seed}\x00{key}\x00{task}\x00{salt}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & 0x7FFF_FFFF_FFFF_FFFF


@dataclass(frozen=True)
class TaskTensor:
    """One task's tensor, as seen by a method's per-task ``prepare`` step."""

    name: str
    task: int
    shape: tuple[int, ...]
    seed: int
    eligible: torch.Tensor | None = None  # flat bool DPT mask, or None (every coordinate)

    def generator(self, salt: str = "") -> torch.Generator:
        """A fresh generator for this (seed, tensor, task): draw ``i`` belongs to flat element ``i``.

        Draw once over the whole tensor (``torch.rand(numel, generator=...)``), so every element's
        draw depends only on (seed, tensor name, task, salt) and its position.
        """
        return torch.Generator().manual_seed(seed_for(self.seed, self.name, self.task, salt))


@dataclass(frozen=True)
class TensorStats:
    """The statistics a method asked for, for one tensor (plain data; see :class:`.stats.Request`).

    ``masks``: per task, the bool coordinates the task claims (its top-K selection within its DPT
    mask, or its DPT mask when no top-K was asked for), shaped like the deltas; empty unless asked.
    ``majority_sign``: the TIES global majority sign, sign(sum over all merged coordinates of
    sign(sum_t w_t trimmed tau_t)), in {-1, 0, 1}; 0 unless asked.
    """

    name: str
    shape: tuple[int, ...]
    masks: Sequence[torch.Tensor] = ()
    majority_sign: float = 0.0
