"""The analysis reads every tensor in flat pieces, so its memory does not grow with the largest tensor.

A tensor of at most ``WHOLE`` entries is one piece, read whole into a reused buffer (one read, the
fast path); a larger one is cut into pieces of ``CHUNK`` entries, each read on its own where the input
allows it (a slice of a safetensors file, of a fine-tune minus its base, of an adapter's delta).
:class:`ChunkedSource` shows the pieces as the tensors of a :class:`~mergekit_dpt.select.TensorSource`
(selections, histograms and counts over pieces in order are the same as over whole tensors: ties go
by position, and the pieces keep positions in order) and reads the next piece on a reader thread
while the current one is being counted (file reads and torch ops release the GIL).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import TypeVar

import torch

from mergekit_dpt.devices import DeviceBuffers
from mergekit_dpt.taskvector.source import VectorSource

CHUNK = 1 << 20  # entries in a piece of a large tensor
WHOLE = 1 << 22  # tensors up to this many entries are one piece
T = TypeVar("T")


@dataclass(frozen=True)
class Piece:
    """Flat entries ``[start, stop)`` of tensor ``name`` (the ``index``-th analysed tensor)."""

    label: str  # its name as a TensorSource tensor: the tensor's own name when it is one piece
    name: str
    index: int
    start: int
    stop: int

    @property
    def size(self) -> int:
        return self.stop - self.start


def plan_pieces(names: Sequence[str], numel: Callable[[str], int], whole_tensors: bool = False) -> list[Piece]:
    """The pieces of ``names`` in order (``whole_tensors``: every tensor is one piece)."""
    pieces = []
    for index, name in enumerate(names):
        n = numel(name)
        if whole_tensors or n <= max(WHOLE, CHUNK):
            pieces.append(Piece(name, name, index, 0, n))
            continue
        for start in range(0, n, CHUNK):
            pieces.append(Piece(f"{name}\x00{start}", name, index, start, min(start + CHUNK, n)))
    return pieces


def piece_map(pieces: Sequence[Piece], by_name: Mapping[str, T]) -> dict[str, T]:
    """``by_name`` (tensor -> scope or group) carried over to piece labels."""
    return {p.label: by_name[p.name] for p in pieces}


class ChunkedSource:
    """A TensorSource whose tensors are the pieces of a :class:`VectorSource` (``values`` borrowed until
    the next call). ``prefetch``: read the next piece on a reader thread."""

    def __init__(self, source: VectorSource, pieces: Sequence[Piece], prefetch: bool = True) -> None:
        self.source = source
        self.label = source.label
        self.pieces = list(pieces)
        self._index = {p.label: i for i, p in enumerate(self.pieces)}
        self._pending: tuple[int, Future[torch.Tensor]] | None = None
        self._pool: ThreadPoolExecutor | None = ThreadPoolExecutor(1, "analysis-reader") if prefetch else None
        self._device = DeviceBuffers(source.device)

    def names(self) -> list[str]:
        return [p.label for p in self.pieces]

    def dtype(self, label: str) -> torch.dtype:
        return self.source.dtype(self.pieces[self._index[label]].name)

    def numel(self, label: str) -> int:
        return self.pieces[self._index[label]].size

    def piece(self, label: str) -> Piece:
        return self.pieces[self._index[label]]

    def values(self, label: str) -> torch.Tensor:
        """The flat values of piece ``label`` (on the analysis device)."""
        i = self._index[label]
        pending, self._pending = self._pending, None
        if pending is not None and pending[0] == i:
            values = pending[1].result()
        else:
            if pending is not None:
                pending[1].result()  # it writes into a buffer: let it finish first (its errors show later)
            values = self._read(i)
        if self._pool is not None and i + 1 < len(self.pieces):
            self._pending = (i + 1, self._pool.submit(self._read, i + 1))
        return self._device.upload("values", values)

    def _read(self, i: int) -> torch.Tensor:
        p = self.pieces[i]
        if p.label == p.name:
            return self.source.read(p.name, slot=i % 2).reshape(-1)
        return self.source.read_range(p.name, p.start, p.stop, slot=i % 2)

    def close(self) -> None:
        """Wait for a read in flight and stop the reader thread."""
        pending, self._pending = self._pending, None
        if pending is not None:
            pending[1].cancel()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


__all__ = ["CHUNK", "WHOLE", "ChunkedSource", "Piece", "piece_map", "plan_pieces"]
