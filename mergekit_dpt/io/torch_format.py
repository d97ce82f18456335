"""PyTorch checkpoints (``.pt``, ``.pth``, ``.bin``, ``.ckpt``), read only with ``weights_only=True``.

Zip-format files (``torch.save`` since 1.6) are loaded with ``mmap=True``, so opening one reads the
pickle but no tensor data; legacy (non-zip) files cannot be mapped and are read whole. Accepted
contents: a flat dict of tensors, or one nested under ``"state_dict"`` (PyTorch Lightning) or
``"model"``, whose non-tensor siblings (epoch, optimizer state, hyper-parameters) are ignored. A pickle
holding anything else (a whole ``nn.Module``, a crafted object carrying code) is refused with
:class:`UnsafeCheckpointError` - it is never unpickled with ``weights_only=False``. A file whose
pickle does not even decode (random bytes, a cut download) is corrupt, a :class:`CheckpointError`
(see :mod:`mergekit_dpt.io.pickles`). Only regular files are opened.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import warnings
from collections.abc import Mapping
from pathlib import Path

import torch

from mergekit_dpt.errors import CheckpointError, UnsafeCheckpointError, format_names
from mergekit_dpt.io.info import DTYPE_CODES, TensorInfo, supported_dtypes
from mergekit_dpt.io.pickles import PickleScan, scan_checkpoint, unsafe_imports
from mergekit_dpt.io.rawio import byte_view, open_regular

NESTED_KEYS = ("state_dict", "model")  # where a training checkpoint keeps its weights
_ZIP_MAGIC = b"PK\x03\x04"
_PICKLE_PROTO = b"\x80"  # pickle protocol >= 2, what torch.save writes in legacy mode
RESAVE_HINT = (
    "If you trust its source, load it in Python and keep only the weights: "
    '`torch.save(model.state_dict(), "model.pt")`, or convert it to safetensors with '
    '`safetensors.torch.save_file(model.state_dict(), "model.safetensors")`.'
)


class TorchFile:
    """The tensors of one PyTorch checkpoint, memory-mapped by torch, copied out on request.

    ``aliases`` maps each tied name to the first name (sorted order) viewing the same storage with the
    same offset, shape and stride; names sharing storage as different views are separate tensors.
    """

    def __init__(self, path: Path, tensors: Mapping[str, torch.Tensor]) -> None:
        self.path = path
        self._tensors = dict(tensors)
        self.infos: dict[str, TensorInfo] = {n: _info(path, n, t) for n, t in sorted(self._tensors.items())}
        self.aliases: dict[str, str] = find_aliases(self._tensors)

    @classmethod
    def open(cls, path: Path) -> TorchFile:
        """Load ``path`` safely; raises :class:`CheckpointError` / :class:`UnsafeCheckpointError`."""
        return cls(path, extract_state_dict(load_weights_only(path), path))

    def metadata(self) -> dict[str, str]:
        return {}

    def header_bytes(self) -> bytes:
        """Stands in for a header: the JSON of the sorted (name, dtype, shape) list."""
        rows = [[name, info.code, list(info.shape)] for name, info in self.infos.items()]
        return json.dumps(rows, separators=(",", ":")).encode("utf-8")

    def read_into(self, name: str, flat: torch.Tensor) -> None:
        """Copy tensor ``name`` into ``flat``, a contiguous 1-D CPU tensor of its dtype and numel."""
        flat.view(self.infos[name].shape).copy_(self._tensors[name])

    def read_bytes(self, name: str, start: int, stop: int) -> bytes:
        """Raw bytes ``[start, stop)`` of tensor ``name`` in row-major order."""
        data = self._tensors[name].contiguous()
        return byte_view(data)[start:stop].tobytes()

    def close(self) -> None:
        self._tensors.clear()  # drops the references to torch's mapping of the file


def load_weights_only(path: Path) -> object:
    """``torch.load(path, map_location="cpu", weights_only=True, mmap=<zip format>)`` with clear errors.

    A failure is classified by scanning the pickle: :class:`UnsafeCheckpointError` when it imports
    code torch refuses, :class:`CheckpointError` (corrupt) when it does not decode.
    """
    fd = open_regular(path)  # a FIFO or device is refused before torch could block on it
    try:
        magic = os.pread(fd, 4, 0)
    finally:
        os.close(fd)
    is_zip = magic == _ZIP_MAGIC
    if not is_zip and not magic.startswith(_PICKLE_PROTO):
        raise _not_a_checkpoint(path, "it is neither a zip archive nor a pickle")
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*pickle protocol", category=UserWarning)
            return torch.load(path, map_location="cpu", weights_only=True, mmap=is_zip)
    except Exception as exc:  # torch raises many types for a file that is no checkpoint
        raise classify_failure(path, exc, scan_checkpoint(path, is_zip)) from None


def classify_failure(path: Path, exc: Exception, scan: PickleScan) -> CheckpointError:
    """The error to report for a failed ``torch.load``: unsafe (code imported), or corrupt, or neither."""
    unsafe = list(dict.fromkeys(unsafe_imports(scan.imports)))
    if unsafe:
        more = f" and {len(unsafe) - 4} more" if len(unsafe) > 4 else ""
        names = ", ".join(f"`{name}`" for name in unsafe[:4]) + more
        return _unsafe(path, f"it references the Python object{'s' if len(unsafe) > 1 else ''} {names}")
    if scan.error is not None:
        return _corrupt(path, f"its pickle does not decode: {scan.error}")
    if isinstance(exc, pickle.UnpicklingError) and "weights only load failed" in str(exc).lower():
        return _unsafe(path, _refusal_reason(exc))
    return _corrupt(path, f"{type(exc).__name__}: {_first_line(exc)}")


def _unsafe(path: Path, reason: str) -> UnsafeCheckpointError:
    return UnsafeCheckpointError(
        f"refused to load {path}: it is a pickle holding more than tensors ({reason}), "
        f"and unpickling it could run arbitrary code. {RESAVE_HINT}"
    )


def _corrupt(path: Path, reason: str) -> CheckpointError:
    return CheckpointError(
        f"{path} is not a PyTorch checkpoint torch.load can read: it is corrupt or truncated ({reason}); "
        "copy or download it again"
    )


def _not_a_checkpoint(path: Path, reason: str) -> CheckpointError:
    return CheckpointError(
        f"{path} is not a PyTorch checkpoint torch.load can read ({reason}); "
        "check the path, or copy/download the file again"
    )


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0][:200] if lines else "no details"


def _refusal_reason(exc: BaseException) -> str:
    match = re.search(r"GLOBAL ([\w.]+)", str(exc))
    if match:
        return f"it references the Python object `{match.group(1)}`"
    return "torch's weights_only loader refused its contents"


def extract_state_dict(obj: object, path: Path) -> dict[str, torch.Tensor]:
    """The flat ``{name: tensor}`` dict of a loaded checkpoint (see the module docstring)."""
    if not isinstance(obj, Mapping):
        raise CheckpointError(
            f"{path} holds a {type(obj).__name__}, not a dict of tensors; save `model.state_dict()` instead"
        )
    if _is_state_dict(obj):
        return _checked(obj, path)
    for key in NESTED_KEYS:
        inner = obj.get(key)
        if isinstance(inner, Mapping):
            stray = sorted(str(k) for k, v in obj.items() if isinstance(v, torch.Tensor))
            if stray:
                raise CheckpointError(
                    f"{path} holds tensors both at its top level ({format_names(stray)}) and under "
                    f"{key!r}; save a single state dict"
                )
            return _checked(inner, path, prefix=f"{key}.")
    return _checked(obj, path)


def _is_state_dict(obj: Mapping[object, object]) -> bool:
    return all(isinstance(v, torch.Tensor) for v in obj.values())


def _checked(obj: Mapping[object, object], path: Path, prefix: str = "") -> dict[str, torch.Tensor]:
    bad_keys = [repr(k) for k in obj if not isinstance(k, str)]
    if bad_keys:
        raise CheckpointError(f"{path}: state dict keys must be strings, found {', '.join(bad_keys[:5])}")
    others = sorted(f"{prefix}{k}" for k, v in obj.items() if not isinstance(v, torch.Tensor))
    if others:
        raise CheckpointError(
            f"{path} holds entries that are not tensors ({format_names(others)}); expected a state dict "
            f"(name -> tensor), optionally nested under {' or '.join(map(repr, NESTED_KEYS))}. "
            'Re-save only the weights: `torch.save(model.state_dict(), "model.pt")`'
        )
    return {str(k): v for k, v in obj.items() if isinstance(v, torch.Tensor)}


def _info(path: Path, name: str, tensor: torch.Tensor) -> TensorInfo:
    if tensor.layout != torch.strided or tensor.is_quantized:
        raise CheckpointError(f"{path}: tensor {name!r} is sparse or quantized, which is not supported")
    if tensor.dtype not in DTYPE_CODES:
        raise CheckpointError(
            f"{path}: tensor {name!r} has dtype {tensor.dtype}, which is not supported "
            f"(supported: {supported_dtypes()}); convert it first"
        )
    return TensorInfo.of(name, tensor)


def find_aliases(tensors: Mapping[str, torch.Tensor]) -> dict[str, str]:
    """Tied names: each later name (sorted order) -> the first name that is the identical view."""
    first: dict[tuple[object, ...], str] = {}
    aliases: dict[str, str] = {}
    for name in sorted(tensors):
        tensor = tensors[name]
        if tensor.numel() == 0:
            continue  # empty tensors share no data; never tie them
        key = (
            tensor.untyped_storage().data_ptr(),
            tensor.storage_offset(),
            tuple(tensor.shape),
            tensor.stride(),
            tensor.dtype,
        )
        if key in first:
            aliases[name] = first[key]
        else:
            first[key] = name
    return aliases
