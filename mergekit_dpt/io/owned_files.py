"""Non-checkpoint outputs (JSON reports, tables, figures, logs) under the same rule as checkpoints.

A folder that received such files holds a small hidden ledger, ``.mergekit_dpt-files.json``, mapping
each file name we wrote to the sha256 of what we wrote. :func:`write_owned` replaces an existing file
only when the ledger lists it with its current contents, so a file of the user's (or one of ours that
the user has since edited) is never overwritten; the write itself is atomic (temp file, fsync, rename).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any

from mergekit_dpt.errors import OutputError
from mergekit_dpt.io import atomic

LEDGER = ".mergekit_dpt-files.json"


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _ledger(folder: Path) -> dict[str, str]:
    try:
        value = json.loads((folder / LEDGER).read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return {}
    if not isinstance(value, dict):
        return {}
    return {k: v for k, v in value.items() if isinstance(k, str) and isinstance(v, str)}


def is_owned(path: Path) -> bool:
    """Whether ``path`` is a regular file this toolkit wrote and nobody changed since."""
    if path.is_symlink() or not path.is_file():
        return False
    recorded = _ledger(path.parent).get(path.name)
    try:
        return recorded is not None and recorded == _digest(path.read_bytes())
    except OSError:
        return False


def check_owned(path: Path, overwrite: bool = False) -> None:
    """Refuse an existing ``path`` that we may not replace (before any work is done)."""
    if os.path.lexists(path) and not overwrite and not is_owned(path):
        what = "a folder" if path.is_dir() else "a file that mergekit_dpt did not write (or that changed since)"
        raise OutputError(f"refusing to replace {path}: it is {what}; choose another path or remove it yourself")


def write_owned(path: str | os.PathLike[str], data: bytes | str, *, overwrite: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically and record it in the folder's ledger.

    An existing file is replaced only if we wrote it and it is unchanged since (``overwrite`` moves
    any other file aside to ``NAME.replaced-<time>`` instead of refusing). Returns the path.
    """
    target = Path(os.fspath(path))
    raw = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    if target.is_dir() and not target.is_symlink():
        raise OutputError(f"cannot write the file {target}: a folder of that name exists; choose another path")
    check_owned(target, overwrite)
    target.parent.mkdir(parents=True, exist_ok=True)
    if os.path.lexists(target) and not is_owned(target):
        atomic.move_aside(target)
    _publish(target, raw)
    ledger = _ledger(target.parent)
    ledger[target.name] = _digest(raw)
    _publish(target.parent / LEDGER, (json.dumps(dict(sorted(ledger.items())), indent=1) + "\n").encode())
    return target


def _publish(target: Path, raw: bytes) -> None:
    temp = atomic.temp_sibling(target)
    try:
        with open(temp, "xb") as f:
            f.write(raw)
            f.flush()
            os.fsync(f.fileno())
        atomic.publish_file(temp, target)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            temp.unlink()
        if isinstance(exc, OSError):
            raise OutputError(f"cannot write {target}: {exc.strerror or exc}; nothing was written") from exc
        raise


def write_figure(fig: Any, path: str | os.PathLike[str], dpi: int = 120) -> Path:
    """Render a matplotlib figure and :func:`write_owned` it (the format from the suffix, PNG by default)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format=Path(os.fspath(path)).suffix.lstrip(".").lower() or "png", dpi=dpi)
    return write_owned(path, buffer.getvalue())
