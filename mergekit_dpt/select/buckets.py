"""The selection core of fused two-pass consumers: locate each threshold's top-bits bucket, then
decide it exactly from the bucket's members.

A consumer that must read every coordinate anyway (the analysis counts overlaps in the same pass)
builds the per-scope histograms of the top ``RADIX_BITS`` key bits with
:func:`~mergekit_dpt.select.radix.top_histograms`, asks :func:`bucket_rank` which bucket holds each
K's threshold, keeps the members of those buckets aside while it reads, and lets
:func:`resolve_bucket` give the exact threshold key and keep-masks. The answer is that of
:func:`~mergekit_dpt.select.select_scoped` (same rule, same position order for ties).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from mergekit_dpt.select.radix import locate_rank
from mergekit_dpt.select.rules import TieRule, keep_count, requested_rank


@dataclass(frozen=True)
class BucketRank:
    """Where the threshold of one K lies in a scope's top-bits histogram.

    ``bucket`` is None when the rule needs no threshold (nothing kept, or everything: ``keep_all``);
    ``above`` counts the keys in higher buckets and ``within`` is the threshold's rank in the bucket.
    """

    k: int
    bucket: int | None
    above: int
    within: int
    keep_all: bool


def bucket_rank(counts: torch.Tensor, size: int, percent: float, rule: TieRule) -> BucketRank:
    """The bucket of the top ``percent``% threshold of a scope of ``size`` eligible coordinates."""
    k = keep_count(size, percent)
    rank = requested_rank(k, size, rule)
    if rank is None:
        return BucketRank(k, None, 0, 0, rule is TieRule.TIES_REFERENCE and k >= size > 0)
    bucket, above, within = locate_rank(counts, rank)
    return BucketRank(k, bucket, above, within, False)


def resolve_bucket(members: Sequence[torch.Tensor], at: BucketRank, rule: TieRule) -> tuple[int, list[torch.Tensor]]:
    """The exact threshold key and, per part of ``members``, which members the rule keeps.

    ``members``: the keys of the threshold bucket, in position order (parts in tensor order, keys in
    ascending flat index), so exact-count ties go to the earliest positions.
    """
    pool = torch.cat(list(members))
    key = int(torch.topk(pool, at.within).values[-1])
    ties_left = at.k - at.above - int((pool > key).sum())
    kept = []
    for part in members:
        keep = part >= key if rule in (TieRule.EXACT_GE, TieRule.TIES_REFERENCE) else part > key
        if rule is TieRule.EXACT_COUNT and ties_left > 0:
            ties = torch.nonzero(part == key).reshape(-1)[:ties_left]
            keep[ties] = True
            ties_left -= ties.numel()
        kept.append(keep)
    return key, kept
