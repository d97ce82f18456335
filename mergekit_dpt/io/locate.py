"""Which files make up a checkpoint path: a file, a Hugging Face folder, or a sharded index.

Folders are searched in Hugging Face's order: ``model.safetensors``, ``model.safetensors.index.json``
(+ shards), ``pytorch_model.bin``, ``pytorch_model.bin.index.json`` (+ shards), and finally a folder
holding exactly one ``*.safetensors`` file. An index file may also be passed directly. An index names
its shards by relative paths inside its folder (``model-00001-of-00002.safetensors``,
``sub/model-00002-of-00002.safetensors``); absolute paths and ``..`` are refused.
"""

from __future__ import annotations

import os
import stat
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from mergekit_dpt.errors import CheckpointError, format_names
from mergekit_dpt.io.jsonio import load_json
from mergekit_dpt.io.rawio import read_small_file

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
MAX_INDEX_SIZE = 100_000_000  # an index lists names; 100 MB would name millions of tensors


@dataclass(frozen=True)
class Located:
    """What :func:`locate` found: the format, the weight files (in order) and the index, if any.

    For sharded formats ``shards[i]`` is the normalised name of ``files[i]`` as ``weight_map`` uses it.
    """

    format: str  # "safetensors" | "safetensors-sharded" | "torch" | "torch-sharded"
    files: tuple[Path, ...]
    weight_map: dict[str, str] | None = None  # tensor name -> shard (a relative POSIX path, normalised)
    index: Path | None = None
    shards: tuple[str, ...] = ()


def locate(path: Path) -> Located:
    """Resolve a user's checkpoint path; raises :class:`CheckpointError` saying what is accepted."""
    mode = _mode(path)
    if mode is None:
        raise CheckpointError(f"{path}: no such file or folder; check the path")
    if stat.S_ISDIR(mode):
        return _locate_folder(path)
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
    # exists(), not is_file(): a FIFO or folder under a weight file's name is refused by name when opened
    if _mode(folder / SAFE_WEIGHTS) is not None:
        return Located("safetensors", (folder / SAFE_WEIGHTS,))
    if _mode(folder / SAFE_INDEX) is not None:
        return _sharded(folder / SAFE_INDEX, "safetensors-sharded")
    if _mode(folder / TORCH_WEIGHTS) is not None:
        return Located("torch", (folder / TORCH_WEIGHTS,))
    if _mode(folder / TORCH_INDEX) is not None:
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
    shards = tuple(sorted(set(weight_map.values())))
    missing = [s for s in shards if _mode(folder / s) is None]  # a FIFO or folder is refused when opened
    if missing:
        raise CheckpointError(
            f"{index} names shard file(s) that do not exist in {folder}: {format_names(missing)}; "
            "the download is incomplete - fetch the missing shards"
        )
    return Located(fmt, tuple(folder / s for s in shards), weight_map, index, shards)


def read_weight_map(index: Path) -> dict[str, str]:
    """The ``weight_map`` of a Hugging Face index file, checked (string names, shards inside the folder).

    Shard names are returned normalised (``./a//b.safetensors`` -> ``a/b.safetensors``), so two
    spellings of one file name one shard.
    """
    document = load_json(read_small_file(index, MAX_INDEX_SIZE), f"cannot read the index {index}: it is corrupt")
    weight_map = document.get("weight_map") if isinstance(document, dict) else None
    if not isinstance(weight_map, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in weight_map.items()
    ):
        raise CheckpointError(f"{index} has no valid 'weight_map' (tensor name -> shard file name)")
    if not weight_map:
        raise CheckpointError(f"{index} lists no tensors; the checkpoint is empty")
    names = {shard: shard_name(shard, index) for shard in set(weight_map.values())}
    return {tensor: names[shard] for tensor, shard in weight_map.items()}


def shard_name(shard: str, index: Path) -> str:
    """``shard`` as a normalised relative POSIX path; :class:`CheckpointError` if it could leave the folder."""
    path = PurePosixPath(shard)
    if not path.parts or path.is_absolute() or ".." in path.parts or "\\" in shard or "\0" in shard:
        raise CheckpointError(
            f"{index} names shard {shard!r} outside its folder (a shard is a relative path below the index's "
            "folder, without '..'); refusing it"
        )
    return path.as_posix()


def _mode(path: Path) -> int | None:
    """``st_mode`` of ``path`` (symlinks followed), ``None`` if nothing is there; never opens it."""
    try:
        return os.stat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError as exc:  # a name too long, a symlink loop, no permission on a folder
        raise CheckpointError(f"cannot access {path}: {exc.strerror}; check the path") from None
    except ValueError:  # an embedded NUL
        raise CheckpointError(f"{str(path)!r} is not a valid path") from None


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
