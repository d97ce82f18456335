"""Exact top-K% selection over many tensors (used by analysis, merge methods and DPT).

See :mod:`mergekit_dpt.select.rules` for the count and tie semantics and
:mod:`mergekit_dpt.select.radix` for the streamed algorithm.
"""

from mergekit_dpt.select.radix import RankAnswer, RankQuery, find_ranks
from mergekit_dpt.select.rules import TieRule, check_percent, keep_count
from mergekit_dpt.select.selection import (
    Selection,
    masks_of,
    select_ranks,
    select_scoped,
    select_topk,
    topk_mask,
)
from mergekit_dpt.select.source import MappingSource, SubsetSource, TensorSource, as_source

__all__ = [
    "MappingSource",
    "RankAnswer",
    "RankQuery",
    "Selection",
    "SubsetSource",
    "TensorSource",
    "TieRule",
    "as_source",
    "check_percent",
    "find_ranks",
    "keep_count",
    "masks_of",
    "select_ranks",
    "select_scoped",
    "select_topk",
    "topk_mask",
]
