"""Exact per-tensor top-K selection for tensors already in memory, by one partition.

The radix selector of :mod:`mergekit_dpt.select.radix` needs a 65536-bin histogram of every coordinate
(about 2 ns per entry on CPU), which dominates per-tensor trims such as mergekit-style TIES. When the
tensor is in memory, the k-th largest magnitude is one ``np.partition`` of the magnitudes' bits (the
float32 bits with the sign cleared order like |x|; NumPy's partition is SIMD, about 0.5 ns an entry
here); the entries above it are the ones after it in the partitioned copy, and a count per chunk
places exact_count's ties. A threshold at 0 (ineligible entries are 0 and must not count), a NaN,
another dtype or device returns None: the caller then uses the radix selector, so the result is
always the exact :class:`~mergekit_dpt.select.Selection` that ``select_scoped`` returns.
Used by the merge engine for per-tensor trims (public as ``mergekit_dpt.select.bracket_selection``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from mergekit_dpt.select.rules import TieRule, requested_rank
from mergekit_dpt.select.selection import Selection, selection_from_answer

MIN_NUMEL = 1 << 12  # below this the radix selector is as fast (its fixed costs dominate neither)
_MAGNITUDE = 0x7FFF_FFFF  # clears the sign bit of a float32
_INF_KEY = 0x7F80_0000  # the key of +inf; NaNs lie above it


def bracket_selection(
    rule: TieRule, values: torch.Tensor, k: int, n_eligible: int, slices: Sequence[slice], names: Sequence[str],
    scratch: torch.Tensor | None = None,
) -> Selection | None:
    """The exact selection of the top ``k`` of ``values`` (flat; ineligible entries already 0), or None.

    ``slices``/``names`` are the chunks the selection is addressed by (for exact-count tie quotas).
    None means "use the radix selector": the threshold is 0, a magnitude is NaN, or the tensor is
    small, not a contiguous float32 tensor or not on the CPU (the radix selector gives the same
    selection on any device). ``scratch``: an int32 CPU buffer of at least ``values.numel()``
    entries to partition in (a caller's reused buffer saves the page faults of a fresh copy).
    """
    n = values.numel()
    rank = requested_rank(k, n_eligible, rule)
    if rank is None or n < MIN_NUMEL or values.dtype != torch.float32 or values.device.type != "cpu" \
            or not values.is_contiguous():
        return None
    bits = values.reshape(-1).view(torch.int32).numpy()
    fits = scratch is not None and scratch.dtype == torch.int32 and scratch.numel() >= n and scratch.is_contiguous()
    into = scratch.view(-1)[:n].numpy() if fits else None  # type: ignore[union-attr]
    ordered = np.bitwise_and(bits, _MAGNITUDE, out=into)  # |x| as keys (a copy, partitioned in place)
    at = n - rank
    ordered.partition(at)
    key = int(ordered[at])
    top = ordered[at:]  # every key >= the threshold key, the threshold first
    if key == 0 or int(top.max()) > _INF_KEY:
        return None
    greater = int(np.count_nonzero(top > key))
    if rule is TieRule.EXACT_COUNT:  # the ties that fill the count, by position (the total is not needed)
        per_chunk = _ties_per_chunk(bits, key, k - greater, slices, names)
        return selection_from_answer(rule, n_eligible, k, torch.int32, key, greater, sum(per_chunk.values()),
                                     per_chunk, names)
    equal = int(np.count_nonzero(top == key)) + int(np.count_nonzero(ordered[:at] == key))
    return selection_from_answer(rule, n_eligible, k, torch.int32, key, greater, equal, {}, names)


def _ties_per_chunk(bits: np.ndarray, key: int, budget: int, slices: Sequence[slice],
                    names: Sequence[str]) -> dict[str, int]:
    """Threshold-equal entries per chunk, chunks in order until ``budget`` ties are placed (the
    chunks after it take no quota in :func:`selection_from_answer`)."""
    counts: dict[str, int] = {}
    scratch = np.empty(min(bits.size, max((s.stop - s.start for s in slices), default=0)), dtype=np.int32)
    for name, sl in zip(names, slices):
        if budget <= 0:
            break
        part = np.bitwise_and(bits[sl], _MAGNITUDE, out=scratch[: sl.stop - sl.start])
        count = int(np.count_nonzero(part == key))
        if count:
            counts[name] = count
            budget -= count
    return counts
