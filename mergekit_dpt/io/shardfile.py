"""One safetensors file of a :class:`~mergekit_dpt.io.writer.CheckpointWriter`, written at planned
offsets (the header last), patched in place before it is finished."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch

from mergekit_dpt.io import atomic
from mergekit_dpt.io.info import TensorInfo
from mergekit_dpt.io.plan import data_layout, reserve_size
from mergekit_dpt.io.rawio import copy_range, write_all
from mergekit_dpt.io.safetensors_format import encode_header, pack_header
from mergekit_dpt.io.writeback import Writeback

SCATTER_GAP = 1 << 16  # bytes between patched entries below which they are rewritten together

_CREATE = os.O_RDWR | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)


class ShardFile:
    """One safetensors file being written at planned offsets (the header is written last)."""

    def __init__(self, path: Path, infos: Sequence[TensorInfo], metadata: Mapping[str, str]) -> None:
        self.path = path
        self.entries = data_layout(infos)
        self.data_len = sum(info.nbytes for info in infos)
        self.reserved = reserve_size(len(encode_header(self.entries, metadata)))
        self.fd = _create(path, self.data_start + self.data_len)
        self.writeback = Writeback()

    @property
    def data_start(self) -> int:
        return 8 + self.reserved

    def write(self, name: str, data: memoryview, offset: int = 0) -> None:
        """``data`` at byte ``offset`` of tensor ``name``'s planned place."""
        start = self.data_start + self.entries[name].begin + offset
        write_all(self.fd, data, start)
        self.writeback.wrote(self.fd, start, len(data))

    def scatter(self, name: str, positions: torch.Tensor, values: torch.Tensor) -> None:
        """Single elements of tensor ``name`` (ascending flat ``positions``): entries closer than
        ``SCATTER_GAP`` bytes share one read-modify-write of the span between them (a few large
        positional reads and writes instead of one system call per element)."""
        import numpy as np

        size = values.element_size()
        begin = self.data_start + self.entries[name].begin
        where = positions.numpy().astype(np.int64)
        raw = values.contiguous().view({1: torch.uint8, 2: torch.int16, 4: torch.int32, 8: torch.int64}[size])
        words = raw.numpy().view({1: np.uint8, 2: np.uint16, 4: np.uint32, 8: np.uint64}[size])
        cuts = np.flatnonzero(np.diff(where) * size > SCATTER_GAP) + 1
        for lo, hi in zip(np.concatenate(([0], cuts)), np.concatenate((cuts, [where.size]))):
            first, last = int(where[lo]), int(where[hi - 1]) + 1
            span = bytearray(os.pread(self.fd, (last - first) * size, begin + first * size))
            if len(span) != (last - first) * size:
                raise OSError(f"short read of {self.path} while patching tensor {name!r}")
            np.frombuffer(span, dtype=words.dtype)[where[lo:hi] - first] = words[lo:hi]
            self.write(name, memoryview(span), first * size)

    def finish(self, metadata: Mapping[str, str]) -> None:
        """Write the header (moving the data if it outgrew its room), fsync and close."""
        header = encode_header(self.entries, metadata)
        if len(header) > self.reserved:
            self._relocate(len(header))
        write_all(self.fd, memoryview(pack_header(header, self.reserved)), 0)
        os.fsync(self.fd)  # the durability point: every byte, whatever write-back started earlier
        self.close()

    def _relocate(self, json_length: int) -> None:
        """Copy the data into a fresh file with a larger header room (slow, but always correct)."""
        reserved = reserve_size(json_length)
        new_path = atomic.temp_sibling(self.path)
        new_fd = _create(new_path, 8 + reserved + self.data_len)
        try:
            copy_range(self.fd, new_fd, self.data_len, self.data_start, 8 + reserved)
            os.replace(new_path, self.path)
        except BaseException:
            os.close(new_fd)
            atomic.discard(new_path)
            raise
        os.close(self.fd)
        self.fd, self.reserved = new_fd, reserved

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


def _create(path: Path, size: int) -> int:
    fd = os.open(path, _CREATE, 0o666)
    try:
        os.ftruncate(fd, size)
    except BaseException:
        os.close(fd)
        raise
    return fd


