"""Positional reads and writes between files and tensor memory, without mmap.

Tensor bytes travel with ``os.preadv`` / ``os.pwrite`` straight between a file descriptor and the
memory of a CPU tensor, so the only resident copy of the data is the one the caller holds (mmap'd
pages would count toward the process RSS). Positional I/O keeps one descriptor usable from several
threads. Files are little-endian (the safetensors byte order); so is every host the toolkit supports,
which :func:`require_little_endian` checks. POSIX only (``os.preadv``/``os.pwrite``).
"""

from __future__ import annotations

import os
import stat
import sys
from pathlib import Path

import torch

from mergekit_dpt.errors import CheckpointError, MergekitDPTError

SAMPLE_BYTES = 256  # bytes per fingerprint sample (start, middle, end of each tensor)
READ_CHUNK = 64 * 2**20  # bytes per preadv call: measured ~15% faster than one huge read


def require_little_endian(error: type[MergekitDPTError] = CheckpointError) -> None:
    """Refuse to run on a big-endian host: tensor bytes are copied without byte swapping."""
    if sys.byteorder != "little":
        raise error("mergekit_dpt reads and writes little-endian tensor data and needs a little-endian host")


def open_regular(path: Path) -> int:
    """A read-only descriptor of ``path`` after checking it is a regular file (symlinks followed).

    A FIFO, device, socket or folder is refused naming it, before anything could block: the type is
    checked with ``stat`` first, and the file is opened non-blocking and checked again with ``fstat``
    (it may have been replaced in between). Raises :class:`CheckpointError`.
    """
    require_regular(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise CheckpointError(f"cannot open {path}: {exc.strerror}") from exc
    try:
        _check_mode(path, os.fstat(fd).st_mode)
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd


def require_regular(path: Path) -> None:
    """Raise :class:`CheckpointError` unless ``path`` exists and is a regular file (symlinks followed)."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such file; check the path") from None
    except OSError as exc:
        raise CheckpointError(f"cannot open {path}: {exc.strerror}") from None
    _check_mode(path, mode)


def special_kind(mode: int) -> str | None:
    """What a file of this ``st_mode`` is when it is not a regular file ("a folder", "a named pipe
    (FIFO)", ...), or None for a regular file. Every reader refuses these before opening them."""
    if stat.S_ISREG(mode):
        return None
    return (
        "a folder" if stat.S_ISDIR(mode)
        else "a named pipe (FIFO)" if stat.S_ISFIFO(mode)
        else "a socket" if stat.S_ISSOCK(mode)
        else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
        else "not a regular file"
    )


def _check_mode(path: Path, mode: int) -> None:
    kind = special_kind(mode)
    if kind is not None:
        raise CheckpointError(f"{path} is {kind}, not a checkpoint file; pass the path of the file itself")


def read_small_file(path: Path, limit: int) -> bytes:
    """All bytes of a regular file (an index, a config) of at most ``limit`` bytes, else :class:`CheckpointError`."""
    fd = open_regular(path)
    try:
        data = bytearray()
        while len(data) <= limit and (chunk := os.read(fd, 2**20)):
            data += chunk
    except OSError as exc:
        raise CheckpointError(f"cannot read {path}: {exc.strerror}") from exc
    finally:
        os.close(fd)
    if len(data) > limit:
        raise CheckpointError(f"{path} is larger than {limit} bytes, far more than such a file needs; check the path")
    return bytes(data)


def byte_view(tensor: torch.Tensor) -> memoryview:
    """The bytes of a contiguous CPU tensor as a writable memoryview (no copy).

    0-d tensors are viewed as one element; empty tensors give an empty view.
    """
    if tensor.device.type != "cpu" or not tensor.is_contiguous():
        raise ValueError("byte_view needs a contiguous CPU tensor")
    flat = tensor.reshape(-1)
    return flat.view(torch.uint8).numpy().data


def read_exact(fd: int, buffer: memoryview, offset: int, path: Path) -> None:
    """Fill ``buffer`` with the bytes of ``fd`` starting at ``offset``; raises if the file ends first."""
    done = 0
    size = len(buffer)
    while done < size:
        count = os.preadv(fd, [buffer[done : done + READ_CHUNK]], offset + done)
        if count == 0:
            raise CheckpointError(
                f"{path}: file ended after {offset + done} bytes while reading {size} bytes at offset "
                f"{offset}; it was truncated or changed while open - copy or download it again"
            )
        done += count


def write_all(fd: int, data: memoryview, offset: int) -> None:
    """Write all of ``data`` at ``offset`` of ``fd`` (``os.pwrite`` may write less than asked)."""
    done = 0
    size = len(data)
    while done < size:
        done += os.pwrite(fd, data[done:], offset + done)


def copy_range(src: int, dst: int, length: int, src_offset: int, dst_offset: int) -> None:
    """Copy ``length`` bytes between two descriptors in bounded chunks (16 MiB at a time)."""
    chunk = 16 * 2**20
    done = 0
    while done < length:
        data = os.pread(src, min(chunk, length - done), src_offset + done)
        if not data:
            raise OSError(f"unexpected end of file while copying at offset {src_offset + done}")
        write_all(dst, memoryview(data), dst_offset + done)
        done += len(data)


def sample_ranges(nbytes: int, size: int = SAMPLE_BYTES) -> list[tuple[int, int]]:
    """Byte ranges ``[start, end)`` sampled by fingerprints: all of a small tensor, else start/middle/end."""
    if nbytes == 0:
        return []
    if nbytes <= 3 * size:
        return [(0, nbytes)]
    middle = nbytes // 2 - size // 2
    return [(0, size), (middle, middle + size), (nbytes - size, nbytes)]
