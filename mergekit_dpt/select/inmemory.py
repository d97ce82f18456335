"""Exact per-tensor top-K selection for tensors already in memory, in one pass of float operations.

The radix selector of :mod:`mergekit_dpt.select.radix` needs a 65536-bin histogram of every coordinate
(about 2 ns per entry on CPU), which dominates per-tensor trims such as mergekit-style TIES. When the
tensor is in memory, a random sample of its magnitudes brackets the k-th largest: one pass then
counts the entries above the bracket and gathers the few inside it (``hardshrink`` differences,
float operations only), and a sort of the bracket gives the exact threshold. When the bracket misses
(an unlucky sample, or a threshold at 0) the caller falls back to the radix selector, so the
result is always the exact :class:`~mergekit_dpt.select.Selection` that ``select_scoped`` returns.
Used by the merge engine for per-tensor trims (public as ``mergekit_dpt.select.bracket_selection``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from mergekit_dpt.select.keys import key_dtype, magnitude_keys
from mergekit_dpt.select.rules import TieRule, requested_rank
from mergekit_dpt.select.selection import Selection, selection_from_answer

SAMPLE = 1 << 14  # sampled magnitudes per tensor
MIN_NUMEL = 1 << 16  # below this the radix selector's passes are cheap enough
_SAMPLE_SEED = 0x5EED  # fixed: the sample only affects speed, never the result


def bracket_selection(
    rule: TieRule, values: torch.Tensor, k: int, n_eligible: int, slices: Sequence[slice], names: Sequence[str]
) -> Selection | None:
    """The exact selection of the top ``k`` of ``values`` (flat; ineligible entries already 0), or None.

    ``slices``/``names`` are the chunks the selection is addressed by (for exact-count tie quotas).
    None means "use the radix selector": the bracket missed, the threshold may be 0, or the tensor is
    small, not float32 or not on the CPU (the radix selector gives the same selection on any device).
    """
    n = values.numel()
    rank = requested_rank(k, n_eligible, rule)
    if rank is None or n < MIN_NUMEL or values.dtype != torch.float32 or values.device.type != "cpu":
        return None
    bounds = _bracket(values, rank, n)
    if bounds is None:
        return None
    lo, hi = bounds
    above, bands = 0, []
    size = min(n, slices[0].stop - slices[0].start)
    top, band = torch.empty(size, dtype=values.dtype), torch.empty(size, dtype=values.dtype)
    for sl in slices:
        m = sl.stop - sl.start
        if math.isfinite(hi):
            torch.hardshrink(values[sl], hi, out=top[:m])  # |x| > hi, others 0
        else:
            top[:m].zero_()
        torch.hardshrink(values[sl], lo, out=band[:m]).sub_(top[:m])  # lo < |x| <= hi, others 0
        above += int(np.count_nonzero(top[:m].numpy()))  # numpy counts and compacts far faster than torch
        flat = band[:m].numpy()
        bands.append(torch.from_numpy(np.abs(flat[flat != 0])))
    inside = sum(b.numel() for b in bands)
    if not above < rank <= above + inside:
        return None
    pool = torch.cat(bands)
    threshold = torch.topk(pool, rank - above, sorted=False).values.min()
    greater = above + int((pool > threshold).sum())
    equal = [int((b == threshold).sum()) for b in bands]
    return _selection(rule, n_eligible, k, float(threshold), greater, equal, names)


def _bracket(values: torch.Tensor, rank: int, n: int) -> tuple[float, float] | None:
    """Magnitudes (lo, hi) with the rank-th largest inside (lo, hi], with high probability."""
    generator = torch.Generator().manual_seed(_SAMPLE_SEED)
    index = torch.randint(0, n, (SAMPLE,), generator=generator)
    sample = values[index].abs().sort(descending=True).values
    q = rank / n
    margin = 5.0 * math.sqrt(SAMPLE * q * (1 - q)) + 8
    hi_at = math.floor(q * SAMPLE - margin)
    lo_at = math.ceil(q * SAMPLE + margin)
    hi = float(sample[hi_at]) if hi_at >= 0 else math.inf
    lo = float(sample[lo_at]) if lo_at < SAMPLE else 0.0
    if lo <= 0 or lo >= hi:
        return None
    return lo, hi


def _selection(
    rule: TieRule, n: int, k: int, threshold: float, greater: int, equal: Sequence[int], names: Sequence[str]
) -> Selection:
    kdtype = key_dtype([torch.float32])
    key = int(magnitude_keys(torch.tensor([threshold], dtype=torch.float32), kdtype)[0])
    per_tensor = {name: count for name, count in zip(names, equal) if count}
    return selection_from_answer(rule, n, k, kdtype, key, greater, sum(equal), per_tensor, names)
