"""Write-back while writing: push an output's dirty pages to the disk as they accumulate.

Without it the kernel keeps the whole output dirty in the page cache and the final ``fsync`` waits
for all of it at once, after the last tensor. :class:`Writeback` starts the write-back of every
``STEP`` bytes as soon as they are written (on the writer's own thread, so compute is not
blocked); the final ``fsync`` and the atomic rename stay exactly as they were, so durability and
the bytes written do not change. ``MERGEKIT_DPT_WRITEBACK`` picks how:

* ``fadvise``: ``posix_fadvise(POSIX_FADV_DONTNEED)`` on the range just written; on Linux this
  starts asynchronous write-back of the range and drops the pages once clean (our output is never
  read back through the cache while it is being written);
* ``fdatasync``: ``os.fdatasync`` every ``STEP`` bytes (waits for the disk on the writer thread);
* ``0`` (default): nothing until the final ``fsync``. On the 2-core benchmark VM (shared, loaded)
  the A/B of a 220M merge was inconclusive (benchmarks/RESULTS.md), so they stay opt-in until a quiet
  A/B (``bench_merge.py``'s ``_wb`` / ``_wbsync`` variants) says otherwise.
"""

from __future__ import annotations

import os

STEP = 64 << 20  # bytes written between two write-back requests
MODES = ("fadvise", "fdatasync", "0")


def writeback_mode() -> str:
    """The ``MERGEKIT_DPT_WRITEBACK`` mode (unset or unknown: ``0``)."""
    mode = os.environ.get("MERGEKIT_DPT_WRITEBACK", "0")
    if mode == "fadvise" and not hasattr(os, "posix_fadvise"):
        return "fdatasync"
    return mode if mode in MODES else "0"


class Writeback:
    """Counts bytes written to one file and requests write-back every ``STEP`` of them."""

    def __init__(self, mode: str | None = None, step: int | None = None) -> None:
        self.mode = mode if mode is not None else writeback_mode()
        self.step = step if step is not None else STEP
        self.pending = 0  # bytes written since the last request
        self.low = -1  # the lowest offset written since the last request
        self.high = 0  # the end of the highest range written since the last request
        self.requests = 0

    def wrote(self, fd: int, offset: int, length: int) -> None:
        if self.mode == "0" or length <= 0:
            return
        self.pending += length
        self.low = offset if self.low < 0 else min(self.low, offset)
        self.high = max(self.high, offset + length)
        if self.pending >= self.step:
            self.flush(fd)

    def flush(self, fd: int) -> None:
        """Request write-back of what was written since the last request (never raises on success paths)."""
        if self.pending == 0:
            return
        try:
            if self.mode == "fdatasync":
                os.fdatasync(fd)
            else:
                os.posix_fadvise(fd, self.low, self.high - self.low, os.POSIX_FADV_DONTNEED)
        except OSError:
            pass  # a hint only: the final fsync reports every real write error
        self.requests += 1
        self.pending, self.low, self.high = 0, -1, 0
