"""Which files make up a checkpoint path: a file, a Hugging Face folder, or a sharded index.

Folders are searched in Hugging Face's order: ``model.safetensors``, ``model.safetensors.index.json``
(+ shards), ``pytorch_model.bin``, ``pytorch_model.bin.index.json`` (+ shards), and finally a folder
holding exactly one ``*.safetensors`` file. An index file may also be passed directly.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from mergekit_dpt.errors import CheckpointError, format_names

SAFETENSORS_SUFFIX = ".safetensors"
TORCH_SUFFIXES = (".pt", ".pth", ".bin", ".ckpt")
SAFE_WEIGHTS = "model.safetensors"
SAFE_INDEX = "model.safetensors.index.json"
TORCH_WEIGHTS = "pytorch_model.bin"
TORCH_INDEX = "pytorch_model.bin.index.json"
WEIGHT_SUFFIXES = (SAFETENSORS_SUFFIX, *TORCH_SUFFIXES, ".h5", ".msgpack", ".gguf", ".onnx")
ACCEPTED = (
    "a .safetensors file; a PyTorch .pt/.pth/.bin/.ckpt file; or a folder holding model.safetensors, "
    "model.safetensors.index.json + shards, pytorch_model.bin, pytorch_model.bin.index.json + shards, "
    "or exactly one *.safetensors file"
)


@dataclass(frozen=True)
class Located:
    """What :func:`locate` found: the format, the weight files (in order) and the index, if any."""

    format: str  # "safetensors" | "safetensors-sharded" | "torch" | "torch-sharded"
    files: tuple[Path, ...]
    weight_map: dict[str, str] | None = None  # tensor name -> shard file name (sharded formats)
    index: Path | None = None


def locate(path: Path) -> Located:
    """Resolve a user's checkpoint path; raises :class:`CheckpointError` saying what is accepted."""
    if path.is_dir():
        return _locate_folder(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such file or folder; check the path")
    name = path.name.lower()
    if name.endswith(".safetensors.index.json"):
        return _sharded(path, "safetensors-sharded")
    if name.endswith(".bin.index.json"):
        return _sharded(path, "torch-sharded")
    if name.endswith(SAFETENSORS_SUFFIX):
        return Located("safetensors", (path,))
    if name.endswith(TORCH_SUFFIXES):
        return Located("torch", (path,))
    raise CheckpointError(f"{path}: unrecognised checkpoint file name; accepted: {ACCEPTED}")


def _locate_folder(folder: Path) -> Located:
    if (folder / SAFE_WEIGHTS).is_file():
        return Located("safetensors", (folder / SAFE_WEIGHTS,))
    if (folder / SAFE_INDEX).is_file():
        return _sharded(folder / SAFE_INDEX, "safetensors-sharded")
    if (folder / TORCH_WEIGHTS).is_file():
        return Located("torch", (folder / TORCH_WEIGHTS,))
    if (folder / TORCH_INDEX).is_file():
        return _sharded(folder / TORCH_INDEX, "torch-sharded")
    candidates = sorted(p for p in folder.glob(f"*{SAFETENSORS_SUFFIX}") if p.is_file())
    if len(candidates) == 1:
        return Located("safetensors", (candidates[0],))
    if candidates:
        names = format_names([p.name for p in candidates])
        raise CheckpointError(
            f"{folder} holds several .safetensors files ({names}) but no {SAFE_INDEX}; "
            "pass one of the files, or add an index"
        )
    raise CheckpointError(f"{folder} holds no checkpoint mergekit_dpt recognises; accepted: {ACCEPTED}")


def _sharded(index: Path, fmt: str) -> Located:
    weight_map = read_weight_map(index)
    folder = index.parent
    shards = sorted(set(weight_map.values()))
    missing = [s for s in shards if not (folder / s).is_file()]
    if missing:
        raise CheckpointError(
            f"{index} names shard file(s) that do not exist in {folder}: {format_names(missing)}; "
            "the download is incomplete - fetch the missing shards"
        )
    return Located(fmt, tuple(folder / s for s in shards), weight_map, index)


def read_weight_map(index: Path) -> dict[str, str]:
    """The ``weight_map`` of a Hugging Face index file, checked (string names, shards in the folder)."""
    try:
        document = json.loads(index.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"cannot read the index {index}: {exc}") from exc
    weight_map = document.get("weight_map") if isinstance(document, dict) else None
    if not isinstance(weight_map, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in weight_map.items()
    ):
        raise CheckpointError(f"{index} has no valid 'weight_map' (tensor name -> shard file name)")
    if not weight_map:
        raise CheckpointError(f"{index} lists no tensors; the checkpoint is empty")
    for shard in set(weight_map.values()):
        parts = PurePosixPath(shard).parts
        if not parts or PurePosixPath(shard).is_absolute() or ".." in parts or "\\" in shard:
            raise CheckpointError(f"{index} names shard {shard!r} outside its folder; refusing it")
    return weight_map


def side_files(folder: Path) -> list[Path]:
    """The non-weight files of a Hugging Face folder (config.json, tokenizer files, ...), sorted.

    Suitable as ``copy_files`` for a writer: weight files, index files, hidden files and
    sub-folders are left out.
    """
    return sorted(
        p
        for p in folder.iterdir()
        if p.is_file()
        and not p.name.startswith(".")
        and not p.name.lower().endswith(WEIGHT_SUFFIXES)
        and not p.name.lower().endswith(".index.json")
    )
