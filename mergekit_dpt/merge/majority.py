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
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import torch

from mergekit_dpt.merge import steps


def fold_enabled() -> bool:
    """``MERGEKIT_DPT_FOLD=0`` computes the majority sign in a pass of its own (the same bytes)."""
    return os.environ.get("MERGEKIT_DPT_FOLD", "1") != "0"


@dataclass
class Held:
    """The entries of one tensor whose merged value may depend on the majority sign."""

    positions: list[torch.Tensor] = field(default_factory=list)  # flat int64 positions
    base: list[torch.Tensor] = field(default_factory=list)
    deltas: list[list[torch.Tensor]] = field(default_factory=list)  # one list of values per task, per chunk

    def joined(self) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
        tasks = len(self.deltas[0])
        return (torch.cat(self.positions), torch.cat(self.base),
                [torch.cat([chunk[t] for chunk in self.deltas]) for t in range(tasks)])


class MajorityFold:
    """Counts the elected signs of the merge pass and holds the sign-dependent entries."""

    def __init__(self, weights: tuple[float, ...],
                 dependent: Callable[[list[torch.Tensor]], torch.Tensor]) -> None:
        self.weights = weights
        self.dependent = dependent  # (trimmed deltas of a chunk) -> bool mask of sign-dependent entries
        self.total = 0.0
        self.held: dict[str, Held] = {}

    def observe(self, key: str, offset: int, base: torch.Tensor, deltas: list[torch.Tensor]) -> None:
        """One chunk of tensor ``key`` (flat entries from ``offset``): the deltas ``combine`` sees."""
        parts = [d if w == 1 else d * w for d, w in zip(deltas, self.weights)]
        self.total += float(steps.elect_sign(parts).sum())  # an integer: exact in any order
        keep = self.dependent(deltas)
        moved = deltas[0] != 0
        for d in deltas[1:]:
            moved |= d != 0
        keep &= moved | (base == 0)
        index = torch.nonzero(keep).reshape(-1)
        if index.numel():
            held = self.held.setdefault(key, Held())
            held.positions.append(index + offset)
            held.base.append(base[index].clone())
            held.deltas.append([d[index].clone() for d in deltas])

    def entries(self) -> Iterator[tuple[str, torch.Tensor, torch.Tensor, list[torch.Tensor]]]:
        """(tensor, positions, base values, deltas) of every tensor with held entries, by name."""
        for key in sorted(self.held):
            yield (key, *self.held[key].joined())

    @property
    def count(self) -> int:
        return sum(int(p.numel()) for h in self.held.values() for p in h.positions)
