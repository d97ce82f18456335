"""``open_checkpoint``: one lazy, context-managed view over every checkpoint format.

Opening reads and validates headers only (for PyTorch zip files: the pickle, with the data mapped by
torch); tensor data is read when asked for, one tensor at a time, into memory the caller owns.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Iterator, Mapping
from pathlib import Path
from types import TracebackType
from typing import Protocol

import torch

from mergekit_dpt.errors import CheckpointError, KeyMismatchError, ParameterError, format_names
from mergekit_dpt.io.info import TensorInfo
from mergekit_dpt.io.locate import Located, locate
from mergekit_dpt.io.rawio import sample_ranges
from mergekit_dpt.io.safetensors_format import SafetensorsFile


class TensorFile(Protocol):
    """One file backing a checkpoint (implemented by SafetensorsFile and TorchFile)."""

    path: Path
    infos: dict[str, TensorInfo]
    aliases: dict[str, str]

    def metadata(self) -> dict[str, str]: ...
    def header_bytes(self) -> bytes: ...
    def read_into(self, name: str, flat: torch.Tensor) -> None: ...
    def read_bytes(self, name: str, start: int, stop: int) -> bytes: ...
    def close(self) -> None: ...


def open_checkpoint(path: str | os.PathLike[str]) -> Checkpoint:
    """Open a checkpoint file or folder lazily; use it as a context manager.

    Raises :class:`~mergekit_dpt.errors.CheckpointError` naming ``path`` when it is missing, holds no
    recognised checkpoint, is truncated or corrupt, holds no tensors, or is an unsafe pickle
    (:class:`~mergekit_dpt.errors.UnsafeCheckpointError`).
    """
    root = Path(os.fspath(path))
    located = locate(root)
    files: list[TensorFile] = []
    try:
        for file in located.files:
            files.append(_open_file(file, located.format))
        owners = _owners(located, files)
    except BaseException:
        for opened in files:
            opened.close()
        raise
    return Checkpoint(root, located, files, owners)


def _open_file(path: Path, fmt: str) -> TensorFile:
    if fmt.startswith("safetensors"):
        return SafetensorsFile.open(path)
    from mergekit_dpt.io.torch_format import TorchFile  # pickles: imported only for .pt/.bin files

    return TorchFile.open(path)


def _owners(located: Located, files: list[TensorFile]) -> dict[str, int]:
    """Tensor name -> index of the file holding it; checks the index against the shards."""
    if located.weight_map is None:
        owners = dict.fromkeys(files[0].infos, 0)
    else:
        position = {shard: i for i, shard in enumerate(located.shards)}
        owners = {name: position[shard] for name, shard in located.weight_map.items()}
        _check_shards(located, files, owners)
    if not owners:
        raise CheckpointError(f"{located.files[0]} holds no tensors; an empty checkpoint cannot be merged or analysed")
    return {name: owners[name] for name in sorted(owners)}


def _check_shards(located: Located, files: list[TensorFile], owners: Mapping[str, int]) -> None:
    listed: list[list[str]] = [[] for _ in files]
    for name, owner in owners.items():
        listed[owner].append(name)
    for file, names in zip(files, listed):
        missing = sorted(n for n in names if n not in file.infos)
        if missing:
            raise CheckpointError(
                f"{file.path} lacks tensor(s) that {located.index} assigns to it: {format_names(missing)}; "
                "the shard is incomplete or the index is out of date"
            )
        if len(file.infos) > len(names):  # every listed name is held, so there are extras
            extra = sorted(file.infos.keys() - set(names))
            warnings.warn(
                f"{file.path} holds tensor(s) not listed in {located.index}, ignored: {format_names(extra)}",
                stacklevel=4,
            )


class Checkpoint:
    """A lazily read checkpoint (see ``docs/dev/CONTRACTS.md``, section ``mergekit_dpt.io``).

    ``keys()`` are sorted and include tied aliases; ``get_tensor`` returns a fresh CPU tensor owned by
    the caller. Use it as a context manager, or call :meth:`close`.
    """

    def __init__(self, path: Path, located: Located, files: list[TensorFile], owners: dict[str, int]) -> None:
        self.path = path
        self.format = located.format
        self.files: list[Path] = [*located.files, *([located.index] if located.index else [])]
        self._files = files
        self._owners = owners
        self.aliases: dict[str, str] = {
            alias: canonical
            for f in files
            for alias, canonical in f.aliases.items()
            if alias in owners and canonical in owners
        }
        self._closed = False

    def __enter__(self) -> Checkpoint:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else f"{len(self)} tensors"
        return f"<Checkpoint {str(self.path)!r} format={self.format} {state}>"

    def close(self) -> None:
        """Release the files; later reads raise :class:`CheckpointError`."""
        if not self._closed:
            self._closed = True
            for file in self._files:
                file.close()

    def keys(self) -> list[str]:
        return list(self._owners)

    def __contains__(self, key: object) -> bool:
        return key in self._owners

    def __len__(self) -> int:
        return len(self._owners)

    def __iter__(self) -> Iterator[str]:
        return iter(self.keys())

    def info(self, key: str) -> TensorInfo:
        """Name, shape, dtype, numel and nbytes of ``key``, from the headers (no data read)."""
        return self._file(key).infos[key]

    def shape(self, key: str) -> tuple[int, ...]:
        return self.info(key).shape

    def dtype(self, key: str) -> torch.dtype:
        return self.info(key).dtype

    def get_tensor(self, key: str, out: torch.Tensor | None = None) -> torch.Tensor:
        """A fresh CPU tensor holding ``key`` (never aliasing file memory).

        ``out``: a contiguous 1-D CPU buffer of the tensor's dtype with at least ``numel`` elements;
        the data is read into its front and a view of the right shape is returned.
        """
        file = self._file(key)
        info = file.infos[key]
        if out is None:
            result = torch.empty(info.shape, dtype=info.dtype)
            file.read_into(key, result.view(-1))
            return result
        flat = _check_out(out, info, self.path)[: info.numel]
        file.read_into(key, flat)
        return flat.view(info.shape)

    def read_range(self, key: str, start: int, stop: int, out: torch.Tensor | None = None) -> torch.Tensor:
        """Elements ``[start, stop)`` of the flattened tensor ``key``, read without the rest (1-D).

        ``out``: a contiguous 1-D CPU buffer of the tensor's dtype with at least ``stop - start``
        elements; the elements are read into its front (positional reads, no allocation) and that
        view is returned.
        """
        file = self._file(key)
        info = file.infos[key]
        if not 0 <= start <= stop <= info.numel:
            raise ParameterError(f"{self.path}: range [{start}, {stop}) is outside tensor {key!r} of {info.numel}")
        size = info.dtype.itemsize
        if out is not None:
            piece = TensorInfo(key, (stop - start,), info.dtype)
            flat = _check_out(out, piece, self.path)[: stop - start]
            reader = getattr(file, "read_range_into", None)
            if reader is not None:
                reader(key, start * size, flat)
            elif stop > start:
                flat.view(torch.uint8).copy_(torch.frombuffer(bytearray(file.read_bytes(key, start * size,
                                                                                         stop * size)),
                                                              dtype=torch.uint8))
            return flat
        raw = bytearray(file.read_bytes(key, start * size, stop * size))
        if not raw:
            return torch.empty(0, dtype=info.dtype)
        return torch.frombuffer(raw, dtype=info.dtype)

    def metadata(self) -> dict[str, str]:
        """String metadata of the (first) safetensors file; ``{}`` for PyTorch files."""
        self._require_open()
        return self._files[0].metadata()

    def num_params(self) -> int:
        """Total numel with tied aliases counted once."""
        return sum(self.info(k).numel for k in self._owners if k not in self.aliases)

    def header_sha256(self) -> str:
        """sha256 over the raw header bytes of every file, in order (PyTorch: sorted name/dtype/shape)."""
        self._require_open()
        digest = hashlib.sha256()
        for file in self._files:
            digest.update(file.header_bytes())
        return digest.hexdigest()

    def fingerprint(self) -> str:
        """sha256 over sorted (name, dtype, shape) plus ~256-byte samples (start, middle, end) of each tensor.

        It depends on the tensors only, not on the format or the metadata: the same weights in a
        ``.pt`` file and in a sharded safetensors folder give the same fingerprint.
        """
        digest = hashlib.sha256()
        for key in self._owners:
            file = self._file(key)
            info = file.infos[key]
            digest.update(json.dumps([key, info.code, list(info.shape)]).encode("utf-8"))
            for start, stop in sample_ranges(info.nbytes):
                digest.update(file.read_bytes(key, start, stop))
        return digest.hexdigest()

    def _file(self, key: str) -> TensorFile:
        self._require_open()
        owner = self._owners.get(key)
        if owner is None:
            import difflib

            close = difflib.get_close_matches(key, self._owners, n=3)
            hint = f"; did you mean {format_names(close)}?" if close else ""
            raise KeyMismatchError(f"{self.path} has no tensor named {key!r}{hint}", missing=[key])
        return self._files[owner]

    def _require_open(self) -> None:
        if self._closed:
            raise CheckpointError(f"{self.path} is closed; reopen it with open_checkpoint")


def _check_out(out: torch.Tensor, info: TensorInfo, path: Path) -> torch.Tensor:
    if out.device.type != "cpu" or out.dim() != 1 or not out.is_contiguous():
        raise ParameterError("out= must be a contiguous 1-D CPU tensor")
    if out.dtype != info.dtype or out.numel() < info.numel:
        raise ParameterError(
            f"{path}: out= for tensor {info.name!r} must have dtype {info.dtype} and at least "
            f"{info.numel} elements, got dtype {out.dtype} with {out.numel()}"
        )
    return out
