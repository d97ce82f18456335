"""The side files of a folder output (config.json, tokenizer files, ...): checked before writing, and
written durably (fsync) into the output's temporary folder."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from mergekit_dpt.errors import OutputError, format_names


def check_copy_files(copy_files: Iterable[str | os.PathLike[str]], folder: bool, path: Path) -> list[Path]:
    sources = [Path(os.fspath(p)) for p in copy_files]
    if sources and not folder:
        raise OutputError(f"cannot copy files next to the single file {path}; give a folder path instead")
    names = [p.name for p in sources]
    problems = {
        "missing": [str(p) for p in sources if not p.is_file()],
        "duplicate names": sorted({n for n in names if names.count(n) > 1}),
        "names of checkpoint files": sorted(n for n in names if n.endswith((".safetensors", ".index.json"))),
    }
    found = [f"{what}: {format_names(items)}" for what, items in problems.items() if items]
    if found:
        raise OutputError(f"cannot copy files into {path} ({'; '.join(found)})")
    return sources


def check_extra_files(extra: Mapping[str, bytes], copied: Sequence[Path], folder: bool,
                       path: Path) -> dict[str, bytes]:
    """Files written from bytes into a folder output (e.g. a config.json with its dtype updated)."""
    if extra and not folder:
        raise OutputError(f"cannot write files next to the single file {path}; give a folder path instead")
    clash = sorted(set(extra) & {p.name for p in copied})
    bad = sorted(n for n in extra if not n or "/" in n or n.startswith(".") or n.endswith((".safetensors",
                                                                                          ".index.json")))
    if clash or bad:
        raise OutputError(f"cannot write {format_names(clash + bad)} into {path} (copied twice, or not a plain "
                          "side-file name)")
    return {n: bytes(extra[n]) for n in sorted(extra)}


def write_durable(path: Path, data: bytes) -> None:
    with open(path, "xb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def copy_durable(source: Path, target: Path) -> None:
    shutil.copyfile(source, target)
    with open(target, "rb+") as f:
        os.fsync(f.fileno())


DTYPE_KEYS = ("torch_dtype", "dtype")  # what transformers versions read a config's dtype from


def with_dtype(document: dict[str, object], dtype: str) -> dict[str, object]:
    """A Hugging Face ``config.json`` document that says ``dtype`` (``torch_dtype`` and/or ``dtype``,
    whichever it holds; both when it holds neither), so ``from_pretrained`` loads the stored dtype."""
    keys = [k for k in DTYPE_KEYS if k in document] or list(DTYPE_KEYS)
    return {**document, **dict.fromkeys(keys, dtype)}


def json_bytes(document: object) -> bytes:
    """A side file's JSON as written: indented, keys sorted, one trailing newline."""
    return (json.dumps(document, indent=2, sort_keys=True) + "\n").encode("utf-8")

