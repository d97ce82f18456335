"""The schedule of a pipelined merge pass: which tensors overlap and which buffers each one uses.

The merge pass runs three stages at once: a reader thread reads the next tensor's inputs into
reused buffers (positional reads release the GIL), the main thread computes the current tensor
(torch ops release the GIL; ``--threads`` intra-op threads), and a writer thread writes the
previous result (see :meth:`mergekit_dpt.merge.api.MergeResult.save`). A :class:`Schedule` names
the buffer slot of every tensor so that no stage overwrites what another one still reads.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

MIN_CAP = 1 << 22  # tensors of up to this many entries are always double-buffered
PIECE_NUMEL = MIN_CAP  # entries per piece of a tensor merged (or read) in pieces (rounded down to a multiple of CHUNK)


def piece_numel(chunk: int) -> int:
    """Entries per piece: ``PIECE_NUMEL`` rounded down to a multiple of ``chunk`` (at least one chunk), so the
    chunk boundaries of pieces are those of the whole tensor."""
    return max(chunk, PIECE_NUMEL // chunk * chunk)


def pipeline_enabled() -> bool:
    """Whether writes may overlap reads and compute (``MERGEKIT_DPT_PIPELINE=0`` switches it off,
    for profiling the stages one after the other; the bytes written are the same either way)."""
    return os.environ.get("MERGEKIT_DPT_PIPELINE", "1") != "0"


def pieces_enabled() -> bool:
    """Whether large tensors of elementwise merges are merged in pieces (``MERGEKIT_DPT_PIECES=0``
    merges every tensor whole; the bytes written are the same either way)."""
    return os.environ.get("MERGEKIT_DPT_PIECES", "1") != "0"


@dataclass(frozen=True)
class Unit:
    """What one step of the merge pass reads, computes and writes: a tensor, or entries
    ``[start, stop)`` of its flat values (``stop`` None: the whole tensor)."""

    key: str
    start: int = 0
    stop: int | None = None

    @property
    def label(self) -> str:
        return self.key if self.stop is None else f"{self.key}\x00{self.start}"

    @property
    def span(self) -> tuple[int, int] | None:
        return None if self.stop is None else (self.start, self.stop)


def split(key: str, numel: int, piece: int) -> list[Unit]:
    """``key`` as pieces of ``piece`` entries (one whole unit when it is not larger)."""
    if numel <= piece:
        return [Unit(key)]
    return [Unit(key, start, min(start + piece, numel)) for start in range(0, numel, piece)]


class Schedule:
    """The order and buffer slots of a pipelined merge pass.

    Tensors of at most ``cap`` entries ("small") alternate between two slots of buffers (inputs
    read ahead, result), so one is read, one computed and the previous result written at once;
    larger ones share one slot ("big"). ``cap`` defaults to the largest tensor / ``units`` (at least
    MIN_CAP); with ``units`` buffers per tensor (the inputs; the result adds one) the small slots
    then cost about 2 x the largest tensor, so peak memory stays near (inputs + 3) x the largest.
    Two big tensors are never scheduled back to back while a small one can go between them.
    """

    def __init__(self, keys: list[str], numels: list[int], units: int, overlap: bool,
                 cap: int | None = None) -> None:
        largest = max(numels, default=0)
        cap = cap if cap is not None else max(MIN_CAP, largest // units)
        self.overlap = overlap
        big = {k for k, n in zip(keys, numels) if n > cap}
        self.keys = _spread(keys, big) if overlap else list(keys)
        self._big = [k in big for k in self.keys]
        self._slots: list[str] = []
        small = 0
        for is_big in self._big:
            self._slots.append("big" if is_big or not overlap else f"s{small % 2}")
            small += not is_big

    def slot(self, index: int) -> str:
        return self._slots[index]

    def next_key(self, index: int) -> str | None:
        return self.keys[index + 1] if index + 1 < len(self.keys) else None

    def can_read_ahead(self, index: int) -> bool:
        """Whether tensor ``index + 1`` uses other buffers than tensor ``index``."""
        return self.overlap and index + 1 < len(self.keys) and self._slots[index + 1] != self._slots[index]


def _spread(keys: list[str], big: set[str]) -> list[str]:
    """``keys`` with a small tensor moved between two big ones that would follow each other."""
    order = list(keys)
    for i in range(1, len(order)):
        if order[i] in big and order[i - 1] in big:
            j = next((j for j in range(i + 1, len(order)) if order[j] not in big), None)
            if j is not None:
                order.insert(i, order.pop(j))
    return order
