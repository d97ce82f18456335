"""Magnitudes as integer keys that sort like the magnitudes themselves.

For IEEE floats, clearing the sign bit and reading the bits as a signed integer gives a key that is
monotone in ``|x|`` (+0 < subnormals < normals < +Inf < NaN). float16 and bfloat16 widen exactly to
float32 first, so one scope may mix dtypes; a scope holding any float64 tensor uses 63-bit keys.
"""

from __future__ import annotations

import torch

_FLOAT32_FAMILY = (torch.float32, torch.float16, torch.bfloat16)


def key_dtype(dtypes: object) -> torch.dtype:
    """int64 if any of the given floating dtypes is float64, else int32."""
    for dtype in dtypes:  # type: ignore[attr-defined]
        if dtype == torch.float64:
            return torch.int64
        if dtype not in _FLOAT32_FAMILY:
            raise TypeError(f"top-K selection needs floating tensors, got {dtype}")
    return torch.int32


def key_bits(kdtype: torch.dtype) -> int:
    """Number of significant bits of a key (the sign bit is always clear)."""
    return 63 if kdtype == torch.int64 else 31


def magnitude_keys(values: torch.Tensor, kdtype: torch.dtype, out: torch.Tensor | None = None) -> torch.Tensor:
    """Flat keys of ``|values|`` in ``kdtype`` (a view of ``out`` when given)."""
    flat = values.reshape(-1)
    if kdtype == torch.int64:
        wide = flat if flat.dtype == torch.float64 else flat.to(torch.float64)
        bits = wide.view(torch.int64)
        mask = 0x7FFF_FFFF_FFFF_FFFF
    else:
        wide = flat if flat.dtype == torch.float32 else flat.to(torch.float32)
        bits = wide.view(torch.int32)
        mask = 0x7FFF_FFFF
    if out is None:
        return torch.bitwise_and(bits, mask)
    target = out[: flat.numel()]
    torch.bitwise_and(bits, mask, out=target)
    return target


def exclude_ineligible(keys: torch.Tensor, eligible: torch.Tensor) -> torch.Tensor:
    """Set ``keys`` to -1 (in place) where the bool mask ``eligible`` is False; returns ``keys``.

    Bit-identical to ``keys.masked_fill_(~eligible, -1)`` but several times faster on CPU: OR-ing
    with ``eligible - 1`` (0 where eligible, all ones = -1 where not) is one vectorised integer op.
    """
    flat = eligible.reshape(-1)
    if flat.dtype != torch.bool:
        flat = flat.bool()
    return keys.bitwise_or_(flat.view(torch.int8) - 1)


def key_to_float(key: int, kdtype: torch.dtype) -> float:
    """The magnitude a key stands for."""
    t = torch.tensor([key], dtype=kdtype)
    return float(t.view(torch.float64 if kdtype == torch.int64 else torch.float32)[0])
