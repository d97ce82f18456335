"""The TIES majority sign, folded into the merge pass (engine-internal).

The majority sign is sign(sum over coordinates of sign(sum_t w_t trimmed_t)); only entries whose
elected sum is exactly 0 depend on it (the method says which, ``MethodSpec.sign_dependent``). So
the merge pass does not wait for a pass of its own: it counts the elected signs while merging,
writes every tensor with a provisional majority of 0, and keeps, for each entry that may depend on
the sign, its flat position, its base value and every task's (trimmed) delta. Once the pass is
over and the sign known, :meth:`MajorityFold.patches` recomputes those entries with the method's
own ``combine`` (elementwise, so the values are bit-identical to a whole-tensor merge) and the
writer patches them in place before the final fsync and rename. An entry whose deltas are all 0
only depends on the sign through the sign of a zero (``base + -0.0``), so it is kept only where
the base is +-0.0. On the 220M Llama about 500 entries in 100 tensors are kept.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from mergekit_dpt.merge import steps


def fold_enabled() -> bool:
    """``MERGEKIT_DPT_FOLD=0`` computes the majority sign in a pass of its own (the same bytes)."""
    return os.environ.get("MERGEKIT_DPT_FOLD", "1") != "0"


@dataclass
class Entries:
    """Held entries of one tensor, in position order (see :meth:`HeldSet.joined`)."""

    positions: torch.Tensor  # flat int64 positions, ascending
    base: torch.Tensor
    deltas: list[torch.Tensor]  # one per task: untrimmed where ``topk``, else as trimmed
    eligible: list[torch.Tensor] | None  # each task's DPT mask at those entries (None: no masks)
    topk: torch.Tensor  # bool: held by a top-K bracket (its deltas are untrimmed)


@dataclass
class _Parts:
    positions: list[torch.Tensor] = field(default_factory=list)
    base: list[torch.Tensor] = field(default_factory=list)
    deltas: list[list[torch.Tensor]] = field(default_factory=list)  # per add: one tensor per task
    eligible: list[list[torch.Tensor] | None] = field(default_factory=list)
    topk: list[torch.Tensor] = field(default_factory=list)


class HeldSet:
    """Entries whose merged value is decided after the merge pass (the folded TIES majority sign,
    the folded global top-K), kept aside per tensor; one mechanism for both kinds."""

    def __init__(self) -> None:
        self._held: dict[str, _Parts] = {}
        self.count = 0

    def add(self, key: str, index: torch.Tensor, offset: int, base: torch.Tensor, deltas: list[torch.Tensor],
            eligible: list[torch.Tensor | None] | None, topk: bool) -> None:
        """Hold entries ``index`` of a flat piece of ``key`` starting at entry ``offset``."""
        if not index.numel():
            return
        parts = self._held.setdefault(key, _Parts())
        parts.positions.append(index + offset)
        parts.base.append(base[index].clone())
        parts.deltas.append([d[index].clone() for d in deltas])
        masks = None if eligible is None or all(m is None for m in eligible) else [
            torch.ones(index.numel(), dtype=torch.bool) if m is None else m[index] for m in eligible]
        parts.eligible.append(masks)
        parts.topk.append(torch.full((index.numel(),), topk, dtype=torch.bool))
        self.count += int(index.numel())

    def keys(self) -> list[str]:
        return sorted(self._held)

    def joined(self, key: str) -> Entries | None:
        parts = self._held.get(key)
        if parts is None:
            return None
        positions = torch.cat(parts.positions)
        order = torch.argsort(positions)
        tasks = len(parts.deltas[0])
        masked = any(m is not None for m in parts.eligible)
        eligible = None
        if masked:
            eligible = [torch.cat([m[t] if m is not None else torch.ones(p.numel(), dtype=torch.bool)
                                   for m, p in zip(parts.eligible, parts.positions)])[order] for t in range(tasks)]
        return Entries(positions[order], torch.cat(parts.base)[order],
                       [torch.cat([d[t] for d in parts.deltas])[order] for t in range(tasks)], eligible,
                       torch.cat(parts.topk)[order])


_NUMPY_FLOATS = (torch.float32, torch.float64, torch.float16)


def _held_np(keep: Any, base: torch.Tensor, deltas: list[torch.Tensor], exclude: torch.Tensor | None) -> Any:
    """Positions where ``keep`` and (some delta is nonzero or the base is +-0.0), less ``exclude``."""
    moved = base.numpy() == 0
    for d in deltas:
        moved |= d.numpy() != 0
    keep = keep & moved
    if exclude is not None:
        keep &= ~exclude.numpy()
    return np.flatnonzero(keep)


class MajorityFold:
    """Counts the elected signs of the merge pass and holds the sign-dependent entries."""

    def __init__(self, weights: tuple[float, ...],
                 dependent: Callable[[list[torch.Tensor], torch.Tensor], torch.Tensor],
                 held: HeldSet | None = None) -> None:
        self.weights = weights
        self.dependent = dependent  # (trimmed deltas of a chunk, elected sign) -> bool mask of sign-dependent entries
        self.total = 0.0
        self.held = held if held is not None else HeldSet()

    def observe(self, key: str, offset: int, base: torch.Tensor, deltas: list[torch.Tensor],
                exclude: torch.Tensor | None = None, eligible: list[torch.Tensor | None] | None = None) -> None:
        """One chunk of tensor ``key`` (flat entries from ``offset``): the deltas ``combine`` sees.

        ``exclude``: entries the top-K fold already holds (their elected signs are corrected later)."""
        elected = steps.elect_sign(steps.weighted(deltas, self.weights))
        self.total += float(elected.sum())  # an integer: exact in any order
        keep = self.dependent(deltas, elected)
        if all(t.dtype in _NUMPY_FLOATS for t in (base, *deltas)):  # NumPy's bool ops: ~6x torch's here
            index = torch.from_numpy(_held_np(keep.numpy(), base, deltas, exclude))
        else:
            moved = deltas[0] != 0
            for d in deltas[1:]:
                moved |= d != 0
            keep &= moved | (base == 0)
            if exclude is not None:
                keep &= ~exclude
            index = torch.nonzero(keep).reshape(-1)
        self.held.add(key, index, offset, base, deltas, eligible, False)

    @property
    def count(self) -> int:
        return self.held.count
