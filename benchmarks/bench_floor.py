"""The I/O floor of a merge, without torch: read every input whole, write one output of the base's size, fsync.

Any merge of these inputs has to do at least this much work: every byte of every input read once,
every byte of the output written once and made durable. Plain Python (no torch, no numpy), with
``readinto`` into one reused buffer and a positional write of the base's bytes, so the number is
what the page cache and the disk give, not a library::

    python benchmarks/bench_floor.py OUT.safetensors BASE.safetensors FT1.safetensors FT2.safetensors

Folders are read file by file (every ``*.safetensors`` in them). Prints the bytes read and written
and the seconds taken as one JSON line.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

CHUNK = 64 * 2**20  # bytes per read: large enough that per-call costs vanish


def files_of(path: Path) -> list[Path]:
    return sorted(path.glob("*.safetensors")) if path.is_dir() else [path]


def read_whole(path: Path, buffer: bytearray, out_fd: int | None) -> int:
    """Read ``path`` in CHUNK pieces into ``buffer``; with ``out_fd``, append each piece there."""
    view = memoryview(buffer)
    total = 0
    with open(path, "rb", buffering=0) as f:
        while True:
            got = f.readinto(view)
            if not got:
                return total
            total += got
            if out_fd is not None:
                written = 0
                while written < got:
                    written += os.write(out_fd, view[written:got])


def floor(out: Path, base: Path, inputs: list[Path]) -> dict[str, float]:
    """Read ``base`` and every input whole; write the base's bytes to ``out`` and fsync it."""
    start = time.perf_counter()
    buffer = bytearray(CHUNK)
    fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        written = sum(read_whole(f, buffer, fd) for f in files_of(base))
        read = written + sum(read_whole(f, buffer, None) for p in inputs for f in files_of(p))
        os.fsync(fd)
    finally:
        os.close(fd)
    return {"read_bytes": read, "written_bytes": written, "seconds": round(time.perf_counter() - start, 3)}


def main(argv: list[str]) -> None:
    if len(argv) < 2:
        raise SystemExit(f"usage: {Path(__file__).name} OUT BASE [INPUT ...]")
    out, base, *inputs = (Path(a) for a in argv)
    print(json.dumps(floor(out, base, inputs)))


if __name__ == "__main__":
    main(sys.argv[1:])
