"""What one merge pass hands around (engine-internal): a tensor as read, and a value to write."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from mergekit_dpt.select import Selection


@dataclass
class Read:
    """One tensor as the engine hands it to a method: flat, compute dtype, in reused buffers."""

    base: torch.Tensor
    deltas: list[torch.Tensor]  # masked, prepared, trimmed (when asked)
    eligible: list[torch.Tensor | None]  # the DPT masks
    selections: list[Selection] | None  # the top-K selection of each task, if asked for
    chunk0: int = 0  # the index of the first chunk (a piece of a tensor starts at chunk0 * CHUNK)


@dataclass(frozen=True)
class Piece:
    """One value the merge pass hands to a writer: a whole tensor (``start`` None) or flat entries
    ``[start, start + value.numel())`` of it. ``sync``: the value is overwritten by the next one."""

    name: str
    value: torch.Tensor
    start: int | None
    sync: bool
