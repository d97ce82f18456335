"""What counts as ours to replace: the stamp every output carries, and the checks against it.

The writer stamps every safetensors file it writes with ``mergekit_dpt_output`` in the metadata: the
names of all the files of that one output (the shards, the index, the copied side files). An existing
target is replaced only when it is ours:

- a single file: a regular safetensors file with our stamp (or the provenance record of an older
  version of the toolkit);
- a folder: only regular files, every ``.safetensors`` one stamped, all stamps naming the same
  output, and every file of the folder among the files that output lists.

Anything else is *foreign*: the writer refuses it (or, when asked to overwrite, moves it aside and
never deletes it). Reading a hostile file here never raises: any problem means "not ours".
"""

from __future__ import annotations

import json
import os
import stat
import struct
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mergekit_dpt.provenance import METADATA_KEY

STAMP_KEY = "mergekit_dpt_output"
_MAX_HEADER = 100_000_000


def stamp(files: Sequence[str] | None = None) -> dict[str, str]:
    """The metadata entry that marks a file as ours: for a folder output, with the names of all its
    ``files``; for a single file without names (so that its bytes do not depend on its name)."""
    record: dict[str, Any] = {"tool": "mergekit_dpt"}
    if files is not None:
        record["files"] = sorted(files)
    return {STAMP_KEY: json.dumps(record, sort_keys=True)}


def _metadata(path: Path) -> dict[str, Any] | None:
    """The ``__metadata__`` of a regular safetensors file, or None for anything else (never raises)."""
    try:
        info = os.stat(path, follow_symlinks=False)
        if not stat.S_ISREG(info.st_mode):
            return None
        with open(path, "rb") as f:
            prefix = f.read(8)
            if len(prefix) < 8:
                return None
            (length,) = struct.unpack("<Q", prefix)
            if length < 2 or length > min(_MAX_HEADER, info.st_size - 8):
                return None
            document = json.loads(f.read(length).decode("utf-8"))
    except (OSError, ValueError, RecursionError, UnicodeDecodeError):
        return None
    meta = document.get("__metadata__") if isinstance(document, dict) else None
    return meta if isinstance(meta, dict) else None


def _record(meta: dict[str, Any], key: str) -> dict[str, Any] | None:
    raw = meta.get(key)
    try:
        value = json.loads(raw) if isinstance(raw, str) else None
    except (ValueError, RecursionError):
        return None
    return value if isinstance(value, dict) and value.get("tool") == "mergekit_dpt" else None


def stamped_files(path: Path) -> list[str] | None:
    """The output file names a stamped file lists; None if the file carries no stamp."""
    meta = _metadata(path)
    record = _record(meta, STAMP_KEY) if meta is not None else None
    files = record.get("files") if record is not None else None
    return [f for f in files if isinstance(f, str)] if isinstance(files, list) else None


def is_our_file(path: Path) -> bool:
    """A regular safetensors file written by this toolkit (stamped, or with an older provenance record)."""
    meta = _metadata(path)
    return meta is not None and (_record(meta, STAMP_KEY) is not None or _record(meta, METADATA_KEY) is not None)


def foreign_file(path: Path) -> str | None:
    """Why an existing single-file target is not ours to replace (None: it is ours)."""
    if path.is_symlink():
        return "it is a symbolic link"
    return None if is_our_file(path) else "mergekit_dpt did not write it"


def foreign_in_folder(folder: Path) -> str | None:
    """Why an existing folder is not ours to replace, naming its first foreign entry (None: all ours)."""
    entries = sorted(folder.iterdir(), key=lambda p: p.name)
    listed: set[str] | None = None
    for entry in entries:
        if entry.is_symlink() or not entry.is_file():
            return f"it holds {entry.name!r}, which is not a regular file"
        if not entry.name.endswith(".safetensors"):
            continue
        files = stamped_files(entry)
        if files is None and is_our_file(entry):
            return f"it holds {entry.name!r}, a checkpoint of its own rather than a shard of one output"
        if files is None:
            return f"it holds {entry.name!r}, which mergekit_dpt did not write"
        if listed is None:
            listed = set(files)
        elif set(files) != listed:
            return f"it holds {entry.name!r}, which belongs to another output than the other shards"
    for entry in entries:
        if listed is None or entry.name not in listed:
            return f"it holds {entry.name!r}, which is not part of a mergekit_dpt output"
    return None
