"""Exact top-K% selection over many tensors (used by analysis, merge methods and DPT).

See :mod:`mergekit_dpt.select.rules` for the count and tie semantics and
:mod:`mergekit_dpt.select.radix` for the streamed algorithm. Every top-K algorithm of the package
lives here, behind these names: the streamed radix selection (``select_*``), the one-pass bracket
for tensors in memory (``bracket_selection``), the hinted gather over a fixed scope
(``TopKAllocator``), the exact top-k over a scope sharded across processes (``sharded_topk``)
and the bucket primitives of fused two-pass consumers (``bucket_rank``,
``resolve_bucket``). Other packages import only from ``mergekit_dpt.select``.
"""

import importlib
from typing import TYPE_CHECKING, Any

from mergekit_dpt.select.buckets import BucketRank, bucket_rank, resolve_bucket
from mergekit_dpt.select.inmemory import bracket_selection
from mergekit_dpt.select.keys import exclude_ineligible, key_bits, key_dtype, key_to_float, magnitude_keys
from mergekit_dpt.select.radix import RADIX_BITS, RankAnswer, RankQuery, find_ranks, scope_sizes, top_histograms
from mergekit_dpt.select.rules import TieRule, check_percent, keep_count, requested_rank
from mergekit_dpt.select.selection import (
    Selection,
    masks_of,
    select_ranks,
    select_scoped,
    select_topk,
    selection_from_answer,
    topk_mask,
)
from mergekit_dpt.select.source import MappingSource, SubsetSource, TensorSource, as_source

if TYPE_CHECKING:
    from mergekit_dpt.select.gather import Allocation, EligiblePool, Request, TopKAllocator
    from mergekit_dpt.select.request import GATHER_FACTOR, GATHER_MIN
    from mergekit_dpt.select.sharded import Collective, FreshRequest, ShardedTopK, sharded_batch, sharded_topk

# DPT's selections, imported on first use (a merge does not need them)
_LAZY = {"Allocation": "gather", "EligiblePool": "gather", "Request": "gather", "TopKAllocator": "gather",
         "Collective": "sharded", "ShardedTopK": "sharded", "sharded_topk": "sharded",
         "FreshRequest": "sharded", "sharded_batch": "sharded", "GATHER_FACTOR": "request", "GATHER_MIN": "request"}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'mergekit_dpt.select' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"mergekit_dpt.select.{module}"), name)
    globals()[name] = value
    return value

__all__ = [
    "GATHER_FACTOR",
    "GATHER_MIN",
    "RADIX_BITS",
    "Allocation",
    "BucketRank",
    "Collective",
    "EligiblePool",
    "FreshRequest",
    "MappingSource",
    "RankAnswer",
    "RankQuery",
    "Request",
    "Selection",
    "ShardedTopK",
    "SubsetSource",
    "TensorSource",
    "TieRule",
    "TopKAllocator",
    "as_source",
    "bracket_selection",
    "bucket_rank",
    "check_percent",
    "exclude_ineligible",
    "find_ranks",
    "keep_count",
    "key_bits",
    "key_dtype",
    "key_to_float",
    "magnitude_keys",
    "masks_of",
    "requested_rank",
    "resolve_bucket",
    "scope_sizes",
    "select_ranks",
    "select_scoped",
    "select_topk",
    "selection_from_answer",
    "sharded_batch",
    "sharded_topk",
    "top_histograms",
    "topk_mask",
]
