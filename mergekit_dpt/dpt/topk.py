"""Per-step allocation: the exact top-k coordinates of the scope by |grad| among eligible ones.

The algorithm (the hinted gather, falling back to the streamed radix selection) lives in
:mod:`mergekit_dpt.select` with every other top-k; DPT uses it under these names.
``tests/dpt/test_topk.py`` checks every path against ``select_topk``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Protocol

import torch

from mergekit_dpt.select import Allocation, Request, TopKAllocator
from mergekit_dpt.select import EligiblePool as Pool

__all__ = ["Allocation", "Allocator", "Pool", "Request", "TopKAllocator"]


class Allocator(Protocol):
    """What the step asks for: ``TopKAllocator`` in one process or replicated, ``ShardedAllocator``
    (:mod:`mergekit_dpt.dpt.sharding`) under FSDP; both exact, ties by global position."""

    hints: dict[str, float]

    def select(self, grads: Mapping[str, torch.Tensor | None], count: int, pool: Pool, stream: str) -> Allocation:
        ...

    def select_all(self, requests: Sequence[Request], apply: Callable[[Request, Allocation], None]) -> None:
        """Answer ``requests`` in order, each seeing what ``apply`` recorded of the earlier ones."""
        ...
