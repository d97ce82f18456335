"""Atomic publication of outputs: temp names beside the target, fsync, ``os.replace``, cleanup.

Nothing is ever written at a target path directly. Files are written as ``.<name>.<random>.tmp`` in the
target's folder (folders as a hidden sibling temp folder), flushed and fsynced, then renamed into
place, so a reader sees either the old target or the complete new one. Refusals (a protected input, a
folder holding foreign files) happen before anything is written.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
from collections.abc import Iterable
from pathlib import Path

from mergekit_dpt.errors import OutputError, format_names

PathLike = str | os.PathLike[str]


def resolve(path: PathLike) -> Path:
    """Absolute path with symlinks resolved (the target need not exist)."""
    return Path(os.path.abspath(os.fspath(path))).resolve()


def _within(child: Path, parent: Path) -> bool:
    return child == parent or parent in child.parents


def check_protected(target: Path, protect: Iterable[PathLike], *, folder: bool) -> None:
    """Refuse a target that is (or, for a folder target, contains) a protected path, or lies inside one."""
    real = resolve(target)
    for item in protect:
        guarded = resolve(item)
        clash = _within(real, guarded) or (folder and _within(guarded, real)) or _same_file(real, guarded)
        if clash:
            raise OutputError(
                f"refusing to write {target}: it would overwrite the input {item}; choose another output path"
            )


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)  # catches hard links
    except OSError:
        return False


def check_replaceable(target: Path, *, folder: bool, allowed_names: Iterable[str] = ()) -> None:
    """A file target must not be a folder; a folder target, if it exists, must hold only files we
    would write ourselves (``*.safetensors``, ``*.index.json``, the copied files)."""
    if not folder:
        if target.is_dir():
            raise OutputError(f"cannot write the file {target}: a folder of that name exists")
        return
    if not target.exists():
        return
    if not target.is_dir():
        raise OutputError(
            f"cannot write the folder {target}: a file of that name exists; remove it, or give a "
            "path ending in .safetensors to write a single file"
        )
    allowed = set(allowed_names)
    foreign = sorted(
        p.name
        for p in target.iterdir()
        if p.is_symlink()
        or not p.is_file()
        or not (p.name.endswith((".safetensors", ".index.json")) or p.name in allowed)
    )
    if foreign:
        raise OutputError(
            f"refusing to replace the folder {target}: it holds files that are not checkpoint files "
            f"({format_names(foreign)}); choose an empty or new output folder"
        )


def temp_sibling(target: Path) -> Path:
    """A fresh hidden temp name in the target's folder: ``.<name>.<random>.tmp``."""
    return target.parent / f".{target.name}.{secrets.token_hex(6)}.tmp"


def make_parents(folder: Path) -> list[Path]:
    """Create ``folder`` and its missing ancestors; return those created (outermost first)."""
    missing = [p for p in [folder, *folder.parents] if not p.exists()]
    missing.reverse()
    for path in missing:
        try:
            path.mkdir()
        except FileExistsError:
            continue
    return missing


def remove_empty_dirs(created: list[Path]) -> None:
    """Undo :func:`make_parents` where the folders are still empty."""
    for path in reversed(created):
        with contextlib.suppress(OSError):
            path.rmdir()


def fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (best effort where directories cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        with contextlib.suppress(OSError):
            os.fsync(fd)
    finally:
        os.close(fd)


def publish_file(temp: Path, target: Path) -> None:
    """Rename a complete, fsynced temp file onto ``target`` (replacing an old file atomically)."""
    os.replace(temp, target)
    fsync_dir(target.parent)


def publish_folder(temp: Path, target: Path) -> None:
    """Move a complete temp folder to ``target``; an existing target folder is swapped out first.

    The swap is two renames: during the short gap between them ``target`` does not exist; if the
    second rename fails the old folder is put back.
    """
    if not target.exists():
        os.replace(temp, target)
    else:
        old = temp_sibling(target)
        os.replace(target, old)
        try:
            os.replace(temp, target)
        except BaseException:
            os.replace(old, target)
            raise
        discard(old)
    fsync_dir(target.parent)


def discard(path: Path) -> None:
    """Remove a temp file or folder, ignoring errors (used on abort)."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(OSError):
            path.unlink()
