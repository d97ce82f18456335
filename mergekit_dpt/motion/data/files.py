"""Opening motion data files: the checks every reader shares, with messages that name file and line.

A data file must be a regular file (a folder, a FIFO or a device is refused before it is opened, so
nothing can block) holding UTF-8 text without NUL bytes. :func:`read_text` returns the whole text,
:func:`text_lines` streams the non-blank lines with their 1-based numbers.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

from mergekit_dpt.errors import DataError
from mergekit_dpt.io.rawio import special_kind


def require_file(path: Path, what: str) -> None:
    """DataError unless ``path`` is a regular file (``what``: e.g. "an ETH/UCY scene file")."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise DataError(f"{path} not found; expected {what}") from None
    except OSError as exc:
        raise DataError(f"{path}: cannot read it ({exc.strerror}); expected {what}") from None
    kind = special_kind(mode)
    if kind is not None:
        raise DataError(f"{path} is {kind}, not a regular file; expected {what}")


def read_text(path: Path, what: str) -> str:
    """The whole text of a UTF-8 file; DataError naming the line of a NUL byte or an undecodable byte."""
    require_file(path, what)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataError(f"{path}: cannot read it ({exc.strerror or exc}); expected {what}") from None
    nul = data.find(b"\0")
    if nul >= 0:
        raise DataError(_binary(path, data.count(b"\n", 0, nul) + 1, what))
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line_start = data.rfind(b"\n", 0, exc.start) + 1
        n = data.count(b"\n", 0, exc.start) + 1
        raise DataError(_undecodable(path, n, data[exc.start], exc.start - line_start, what)) from None


def text_lines(path: Path, what: str) -> Iterator[tuple[int, str]]:
    """``(line number, stripped text)`` of every non-blank line of a UTF-8 text file, read as a stream."""
    require_file(path, what)
    try:
        with open(path, "rb") as fh:
            for n, raw in enumerate(fh, 1):
                if b"\0" in raw:
                    raise DataError(_binary(path, n, what))
                try:
                    line = raw.decode("utf-8").strip()
                except UnicodeDecodeError as exc:
                    raise DataError(_undecodable(path, n, raw[exc.start], exc.start, what)) from None
                if line:
                    yield n, line
    except OSError as exc:
        raise DataError(f"{path}: cannot read it ({exc.strerror or exc}); expected {what}") from None


def _binary(path: Path, n: int, what: str) -> str:
    return f"{path}:{n}: a NUL byte; this is a binary file, expected {what}"


def _undecodable(path: Path, n: int, byte: int, column: int, what: str) -> str:
    return (f"{path}:{n}: not UTF-8 text (byte {byte:#04x} at column {column + 1}): a binary file, or text in "
            f"another encoding? expected {what}")
