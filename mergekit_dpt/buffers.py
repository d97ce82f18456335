"""Reusable scratch tensors: streaming passes page-fault on fresh allocations, so they reuse buffers."""

from __future__ import annotations

import torch


class Buffers:
    """Named flat scratch tensors, grown on demand and reused (fresh memory page-faults)."""

    def __init__(self) -> None:
        self._bufs: dict[tuple[str, torch.dtype], torch.Tensor] = {}

    def get(self, name: str, n: int, dtype: torch.dtype) -> torch.Tensor:
        """The first ``n`` elements of buffer ``name`` of ``dtype`` (contents undefined)."""
        buf = self._bufs.get((name, dtype))
        if buf is None or buf.numel() < n:
            buf = torch.empty(max(n, 1), dtype=dtype)
            self._bufs[(name, dtype)] = buf
        return buf[:n]
