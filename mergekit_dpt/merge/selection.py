"""Applying a top-K :class:`~mergekit_dpt.select.Selection` to one tensor's deltas (engine-internal).

The engine feeds the selector each task's delta in flat chunks of ``CHUNK`` entries, named
``chunk_name(task, key, chunk)`` (exact-count tie quotas are addressed by these names), and trims or
masks the deltas chunk by chunk with the same names. Methods never see chunks: they receive the
trimmed deltas and, if they ask for them, the keep-masks as plain tensors.
"""

from __future__ import annotations

import torch

from mergekit_dpt.select import Selection, TieRule, magnitude_keys
from mergekit_dpt.taskvector.stores import Buffers

CHUNK = 1 << 18  # elements per chunk: bounds the engine's temporaries; never changes a result


def chunk_slices(numel: int) -> list[slice]:
    """The flat slices ``[0, CHUNK), [CHUNK, 2 CHUNK), ...`` covering ``numel`` elements."""
    return [slice(start, min(start + CHUNK, numel)) for start in range(0, numel, CHUNK)]


def chunk_name(task: int, key: str, chunk: int) -> str:
    """The name under which chunk ``chunk`` of task ``task``'s tensor ``key`` enters a selection."""
    return f"{task}/{chunk}/{key}"


def exclude_ineligible(keys: torch.Tensor, eligible: torch.Tensor | None) -> torch.Tensor:
    """Keys of coordinates outside ``eligible`` set to -1 (they never enter a top-K), in place."""
    if eligible is not None:
        keys.masked_fill_(~eligible.reshape(-1), -1)
    return keys


def selection_mask(
    selection: Selection, task: int, key: str, chunk: int, values: torch.Tensor, eligible: torch.Tensor | None,
    scratch: Buffers | None = None,
) -> torch.Tensor:
    """The bool keep-mask of one chunk of a task's tensor under ``selection``.

    Equal to ``selection.mask_keys(chunk_name(...), keys)``; with ``scratch`` the keys and the mask
    live in reused buffers (the mask is then valid until the next call with the same scratch).
    """
    n = values.numel()
    if selection.threshold_key is None:
        if eligible is not None and selection.keep_all:
            return eligible.reshape(-1).clone()
        return torch.full((n,), selection.keep_all, dtype=torch.bool, device=values.device)
    pool = scratch if scratch is not None else Buffers()
    keys = magnitude_keys(values, selection.key_dtype, out=pool.get("mask_keys", n, selection.key_dtype))
    exclude_ineligible(keys, eligible)
    if selection.rule is TieRule.EXACT_COUNT and selection.tie_quota.get(chunk_name(task, key, chunk)):
        return selection.mask_keys(chunk_name(task, key, chunk), keys)
    out = pool.get(f"mask{task}", n, torch.bool)
    compare = torch.gt if selection.rule in (TieRule.STRICT_GT, TieRule.EXACT_COUNT) else torch.ge
    return compare(keys, selection.threshold_key, out=out)


_INCLUSIVE = (TieRule.EXACT_GE, TieRule.TIES_REFERENCE)


def shrink_to_selection(selection: Selection, task: int, key: str, chunk: int, values: torch.Tensor) -> None:
    """Zero, in place, the entries of a chunk that ``selection`` does not keep.

    The fast path of ``values *= selection_mask(...)`` (one float operation instead of bool masks);
    coordinates outside a DPT mask must already be 0. Bit-identical to masking.
    """
    from mergekit_dpt.merge.steps import shrink

    if selection.threshold_key is None or selection.threshold is None:
        if not selection.keep_all:
            values.zero_()
        return
    if selection.key_dtype == torch.int64 and values.dtype != torch.float64:  # mixed-precision scope
        values.mul_(selection_mask(selection, task, key, chunk, values, None))
        return
    quota = selection.tie_quota.get(chunk_name(task, key, chunk), 0) if selection.rule is TieRule.EXACT_COUNT else 0
    if quota:
        ties = torch.nonzero(values.abs() == selection.threshold).reshape(-1)[:quota]
        saved = values[ties]
    shrink(values, selection.threshold, inclusive=selection.rule in _INCLUSIVE, out=values)
    if quota:
        values[ties] = saved


def keeps_zeros(selection: Selection) -> bool:
    """Whether the selection may keep entries equal to 0 (then keep-masks need the exact selection)."""
    if selection.threshold_key is None:
        return selection.keep_all
    return selection.threshold == 0 and selection.rule is not TieRule.STRICT_GT
