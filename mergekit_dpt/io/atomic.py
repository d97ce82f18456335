"""Atomic publication of outputs: temp names beside the target, fsync, ``os.replace``, cleanup.

Nothing is ever written at a target path directly. Files are written as ``.<name>.<random>.tmp`` in the
target's folder (folders as a hidden sibling temp folder), flushed and fsynced, then renamed into
place, so a reader sees either the old target or the complete new one. Refusals (a protected input, a
target that is not ours to replace) happen before anything is written. Temp names carry the writing
process's pid, and the writer holds them locked, so a later run can remove what a killed one left.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import secrets
import shutil
import time
from collections.abc import Iterable
from pathlib import Path

from mergekit_dpt.errors import OutputError
from mergekit_dpt.io import ownership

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


def check_replaceable(target: Path, *, folder: bool) -> str | None:
    """Whether an existing ``target`` may be replaced: raises when it never may (a folder where a file
    is wanted, or the other way round, or a non-regular file); returns why it is *foreign* (not written
    by us, see :mod:`mergekit_dpt.io.ownership`), or None when it is absent or ours."""
    if not os.path.lexists(target):
        return None
    if not folder:
        if target.is_dir() and not target.is_symlink():
            raise OutputError(f"cannot write the file {target}: a folder of that name exists; choose another path")
        if not target.is_symlink() and not target.is_file():
            raise OutputError(f"cannot write {target}: it exists and is not a regular file; choose another path")
        return ownership.foreign_file(target)
    if target.is_symlink():
        return "it is a symbolic link"
    if not target.is_dir():
        raise OutputError(
            f"cannot write the folder {target}: a file of that name exists; remove it, or give a "
            "path ending in .safetensors to write a single file"
        )
    return ownership.foreign_in_folder(target)


def refuse_foreign(target: Path, reason: str) -> OutputError:
    """The error for a foreign target without ``overwrite``."""
    return OutputError(
        f"refusing to replace {target}: {reason}. Nothing was written; choose another output path, or "
        f"pass --overwrite to replace it (the existing one is then kept as {target.name}.replaced-<time>)"
    )


def move_aside(target: Path) -> Path:
    """Rename a foreign ``target`` to a free ``<name>.replaced-<UTC time>[-n]`` beside it (never deletes)."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    for n in range(1000):
        backup = target.with_name(f"{target.name}.replaced-{stamp}" + (f"-{n}" if n else ""))
        if os.path.lexists(backup):
            continue
        os.rename(target, backup)  # same folder: atomic, nothing copied or removed
        return backup
    raise OutputError(f"cannot move {target} aside: too many earlier backups of it; remove some")


def temp_sibling(target: Path) -> Path:
    """A fresh hidden temp name in the target's folder: ``.<name>.<pid>-<random>.tmp``.

    The pid lets a later run tell the temp files of a killed process (see :func:`remove_stale`).
    """
    return target.parent / f".{target.name}.{os.getpid()}-{secrets.token_hex(6)}.tmp"


def _temp_pattern(target: Path) -> re.Pattern[str]:
    return re.compile(rf"\.{re.escape(target.name)}\.(\d+)-[0-9a-f]{{12}}\.tmp")


def lock(path: Path) -> int:
    """Hold an exclusive lock on a temp file or folder while it is written; returns the fd to close."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    with contextlib.suppress(OSError):  # a file system without locks: the pid alone guards the temp
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    return fd


def _is_stale(path: Path, pid: int) -> bool:
    """A temp whose process is gone and that nobody holds locked."""
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
        return False  # the process lives (or the pid was reused): leave its temp alone
    except ProcessLookupError:
        pass
    except OSError:
        return False  # it exists but is not ours to signal
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except OSError:
        return False
    finally:
        os.close(fd)


def remove_stale(target: Path) -> list[Path]:
    """Remove the temp files and folders of ``target`` left by killed processes; returns them.

    Only names of our exact temp pattern are considered, and only those whose process no longer
    runs and which no process holds locked.
    """
    folder = target.parent
    pattern = _temp_pattern(target)
    removed = []
    try:
        names = os.listdir(folder)
    except OSError:
        return []
    for name in sorted(names):
        match = pattern.fullmatch(name)
        if match and _is_stale(folder / name, int(match.group(1))):
            discard(folder / name)
            removed.append(folder / name)
    return removed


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
    if not os.path.lexists(target):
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
