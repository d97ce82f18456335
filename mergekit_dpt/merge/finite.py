"""The engine's check that a merged or cast tensor stayed finite (engine-internal)."""

from __future__ import annotations

from typing import Any

import torch

from mergekit_dpt.checks import all_finite
from mergekit_dpt.errors import NonFiniteError


def check_merged(method: str, allow: bool, record: dict[str, dict[str, Any]], key: str, values: torch.Tensor,
                 sources: list[torch.Tensor], cast_from: torch.dtype | None,
                 parts: dict[tuple[str, bool], int] | None = None, numel: int | None = None) -> None:
    """A merged or cast tensor that became NaN/Inf: an error (or, with ``allow``, an entry in ``record``).

    ``sources`` are what ``values`` came from (base and deltas for a merge, the uncast values for a
    cast): non-finite values already there are the inputs', not an overflow. ``values`` may be one
    part of a tensor of ``numel`` entries merged in parts: ``parts`` then adds up the counts of the
    parts of each stage (merge, cast), so ``record`` holds what the whole tensor would give.
    """
    if all_finite(values):
        return
    bad = int((~torch.isfinite(values)).sum())
    total = numel if numel is not None else values.numel()
    inherited = sum(int((~torch.isfinite(s)).sum()) for s in sources if not all_finite(s))
    if allow:
        entry = record.setdefault(key, {"nonfinite": 0, "of": total, "cause": ""})
        if parts is not None:
            stage = (key, cast_from is not None)
            parts[stage] = parts.get(stage, 0) + bad
            bad = parts[stage]
        entry["nonfinite"] = max(entry["nonfinite"], bad)
        entry["cause"] = _cause(method, values, cast_from, inherited)
        return
    at_least = "at least " if total != values.numel() else ""
    raise NonFiniteError(
        f"tensor {key!r} would be written with {at_least}{bad:,} of {total:,} values NaN or Inf: "
        f"{_cause(method, values, cast_from, inherited)}. Nothing was written; "
        + _advice(cast_from, inherited)
    )


def _cause(method: str, values: torch.Tensor, cast_from: torch.dtype | None, inherited: int) -> str:
    if inherited:
        where = "the inputs" if cast_from is None else "the values before the cast"
        return f"{where} already held {inherited:,} NaN/Inf values"
    if cast_from is not None:
        return (f"overflow in the cast from {str(cast_from).replace('torch.', '')} to "
                f"{str(values.dtype).replace('torch.', '')} (largest finite value {torch.finfo(values.dtype).max:.4g})")
    return f"overflow in the arithmetic of {method!r} (the inputs are finite)"


def _advice(cast_from: torch.dtype | None, inherited: int) -> str:
    if inherited:
        return "fix the input, or pass --allow-nonfinite to write it anyway"
    if cast_from is not None:
        return "choose a wider --dtype (float32 or bfloat16), or pass --allow-nonfinite to write it anyway"
    return "lower --lambda or --weights, or pass --allow-nonfinite to write it anyway"


def shape_of(value: object) -> str:
    return f"of shape {list(value.shape)}" if isinstance(value, torch.Tensor) else ""
