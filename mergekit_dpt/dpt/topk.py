"""Per-step allocation: the exact top-k coordinates of the scope by |grad| among eligible ones.

The algorithm (the hinted gather, falling back to the streamed radix selection) lives in
:mod:`mergekit_dpt.select` with every other top-k; DPT uses it under these names.
``tests/dpt/test_topk.py`` checks every path against ``select_topk``.
"""

from __future__ import annotations

from mergekit_dpt.select import Allocation, TopKAllocator
from mergekit_dpt.select import EligiblePool as Pool

__all__ = ["Allocation", "Pool", "TopKAllocator"]
