"""What a hinted top-k request is and what it answers (shared by the one-process and the batched gathers).

:class:`Allocation` is the answer (sorted flat indices per tensor, on the gradients' device),
:class:`EligiblePool` says which coordinates a request may choose, :class:`Request` is one request of
a batch (:meth:`mergekit_dpt.select.gather.TopKAllocator.select_all`). The constants tune the hints
(see :mod:`mergekit_dpt.select.gather`); they change the speed only, never an answer.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

import torch

GATHER_FACTOR = 16  # a gather holding more than this many times k candidates ...
GATHER_MIN = 1 << 16  # ... (or this many, whichever is larger) is pruned to its top k
HINT_RANK = 8  # the next hint is the magnitude of the (8k)-th largest gathered candidate
HINT_BACKOFF = 0.8  # or, when fewer were gathered, the hint used times this
RADIX_BACKOFF = 0.8  # after a radix selection, the next hint is its threshold times this
RETRY_FACTOR = 1.0 / 16  # a gather with too few candidates is retried once with the hint times this


class EligiblePool(Protocol):
    """Which coordinates a request may choose."""

    def full(self, name: str) -> torch.Tensor:
        """The bool mask of eligible coordinates of tensor ``name`` (its shape)."""
        ...

    def at(self, name: str, index: torch.Tensor) -> torch.Tensor:
        """Eligibility at the flat indices ``index`` of tensor ``name``."""
        ...


@dataclass(frozen=True)
class Allocation:
    """The chosen coordinates: sorted flat int64 indices per tensor (tensors with none left out)."""

    index: Mapping[str, torch.Tensor]
    count: int
    threshold: float  # the k-th largest magnitude (0.0 when nothing was asked for)
    gathered: bool  # True: answered from the hinted gather; False: radix selection


@dataclass(frozen=True)
class Request:
    """One request of a batch: the top ``count`` coordinates of ``pool`` by |grad| for ``owner``.

    The requests of a batch are answered as if one after the other, each seeing what the earlier
    ones took: a ``fresh`` request chooses among free coordinates (``pool`` as it is before the
    batch, less those earlier fresh requests took) and its coordinates become ``owner``'s; a request
    that is not fresh chooses among coordinates owned by someone else (``pool`` as it is before the
    batch, plus those earlier fresh requests of other owners took) and changes no ownership. This is
    what DPT's step asks for: per task, forced overlap from the other tasks' masks, then its new
    unassigned coordinates. ``stream`` names the hint to use and update.
    """

    grads: Mapping[str, torch.Tensor | None]
    count: int
    pool: EligiblePool
    stream: str
    owner: str
    fresh: bool = True


def key_of(value: float, kdtype: torch.dtype) -> int:
    """The integer key of a non-negative magnitude (inverse of ``key_to_float``; on the host, no tensor)."""
    if kdtype == torch.int64:
        return int(struct.unpack("<q", struct.pack("<d", value))[0])
    try:
        packed = struct.pack("<f", value)  # rounds to the nearest float32, as torch does
    except OverflowError:
        packed = struct.pack("<f", math.inf)
    return int(struct.unpack("<i", packed)[0])


def float_of(key: int, kdtype: torch.dtype) -> float:
    """``key_to_float`` on the host, no tensor."""
    if kdtype == torch.int64:
        return float(struct.unpack("<d", struct.pack("<q", key))[0])
    return float(struct.unpack("<f", struct.pack("<i", key))[0])
