"""The safetensors file format: header parsing and validation, header encoding, a lazy file reader.

Layout (https://github.com/huggingface/safetensors): an 8-byte little-endian unsigned header length
``n``, ``n`` bytes of JSON (``{"name": {"dtype": "F32", "shape": [2, 3], "data_offsets": [b, e]}, ...,
"__metadata__": {"k": "v"}}``), then the data section; offsets are relative to its start (``8 + n``),
tensors are packed without holes, little-endian, row-major. The header is validated completely at
open time, so a truncated or corrupt file is reported before any merge starts.
"""

from __future__ import annotations

import json
import operator
import os
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import torch

from mergekit_dpt.errors import CheckpointError
from mergekit_dpt.io.info import SAFETENSORS_DTYPES, TensorInfo, supported_dtypes
from mergekit_dpt.io.jsonio import load_json, paused_gc, unique_keys
from mergekit_dpt.io.rawio import byte_view, open_regular, read_exact, require_little_endian

MAX_HEADER_SIZE = 100_000_000  # the limit of the reference implementation
METADATA = "__metadata__"


class Entry(NamedTuple):
    """One tensor of a safetensors header: its info and its byte range in the data section.

    A named tuple, not a dataclass: a header may hold a million entries.
    """

    info: TensorInfo
    begin: int
    end: int


@dataclass(frozen=True)
class Header:
    """A parsed, validated header. ``raw`` is the 8-byte length plus the JSON bytes, as stored."""

    entries: dict[str, Entry]
    metadata: dict[str, str]
    data_start: int
    raw: bytes


def header_length(prefix: bytes, file_size: int, path: Path) -> int:
    """The JSON length from the first 8 bytes, checked against the file size."""
    if len(prefix) < 8:
        raise CheckpointError(f"{path} is not a safetensors file: it has only {file_size} bytes")
    (length,) = struct.unpack("<Q", prefix[:8])
    if length < 2 or length > MAX_HEADER_SIZE:
        raise CheckpointError(
            f"{path} is not a safetensors file (its first 8 bytes give a header length of {length}); "
            "check that it really is a .safetensors file"
        )
    if 8 + length > file_size:
        raise CheckpointError(
            f"{path} is truncated or not a safetensors file: its header needs {8 + length} bytes but the "
            f"file has {file_size}; copy or download it again"
        )
    return length


def parse_header(raw_json: bytes, data_len: int, path: Path) -> tuple[dict[str, Entry], dict[str, str]]:
    """Entries and metadata of a header's JSON bytes, validated against the data section length.

    Linear in the header size, and lean: well-formed tensor entries are compacted while the JSON
    is decoded (:class:`_Compactor`), each is dropped as soon as its :class:`Entry` is built, and the
    garbage collector is paused meanwhile (a million fresh objects would make it rescan the heap).
    """
    if not raw_json.startswith(b"{"):
        raise CheckpointError(f"{path} is not a safetensors file: its header is not a JSON object")
    with paused_gc():
        document = load_json(raw_json, f"{path} has a corrupt safetensors header", hook=_Compactor())
        if not isinstance(document, dict):
            raise CheckpointError(f"{path} is not a safetensors file: its header is not a JSON object")
        metadata = _parse_metadata(document.pop(METADATA, {}), path)
        entries = {name: _entry(name, document.pop(name), path) for name in list(document)}
    check_layout(entries, data_len, path)
    return entries, metadata


def _parse_metadata(value: object, path: Path) -> dict[str, str]:
    if not isinstance(value, dict) or not all(isinstance(v, str) for v in value.values()):
        raise CheckpointError(
            f"{path}: the safetensors __metadata__ must map strings to strings; the file is corrupt or was "
            "written by a tool that does not follow the format"
        )
    return dict(value)


class _Fields(NamedTuple):
    """The fields of one tensor entry, checked for form (types, non-negative counts)."""

    dtype: torch.dtype
    shape: tuple[int, ...]
    begin: int
    end: int


_FIELDS = frozenset(("dtype", "shape", "data_offsets"))


class _Compactor:
    """``object_pairs_hook`` for a header: a well-formed ``{"dtype", "shape", "data_offsets"}`` object
    becomes :class:`_Fields` the moment it is decoded (equal shapes share one tuple); every other
    object stays a dict, duplicate keys refused, for :func:`_fields` to explain what is wrong."""

    def __init__(self) -> None:
        self.shapes: dict[tuple[int, ...], tuple[int, ...]] = {}

    def __call__(self, pairs: list[tuple[str, Any]]) -> Any:
        if len(pairs) != 3:
            return unique_keys(pairs)
        value = dict(pairs)
        code, shape, offsets = value.get("dtype"), value.get("shape"), value.get("data_offsets")
        dtype = SAFETENSORS_DTYPES.get(code) if type(code) is str else None
        if dtype is None or type(shape) is not list or type(offsets) is not list or len(offsets) != 2:
            return unique_keys(pairs)
        if not (_are_counts(shape) and _are_counts(offsets)):
            return value
        key = tuple(shape)
        return _Fields(dtype, self.shapes.setdefault(key, key), offsets[0], offsets[1])


def _entry(name: str, value: object, path: Path) -> Entry:
    fields = value if type(value) is _Fields else _fields(name, value, path)
    info = TensorInfo(name, fields.shape, fields.dtype)
    if fields.end - fields.begin != info.nbytes:
        raise CheckpointError(
            f"{path}: tensor {name!r}: data_offsets {[fields.begin, fields.end]} span {fields.end - fields.begin} "
            f"bytes but dtype {info.code} and shape {list(info.shape)} need {info.nbytes}; the file is corrupt"
        )
    return Entry(info, fields.begin, fields.end)


def _fields(name: str, value: object, path: Path) -> _Fields:
    """Check an entry the compactor left as it was (one with extra keys, or a broken one)."""
    where = f"{path}: tensor {name!r}"
    if not isinstance(value, dict) or not value.keys() >= _FIELDS:
        raise CheckpointError(f"{where} lacks dtype, shape or data_offsets in the header; the file is corrupt")
    code, shape, offsets = value["dtype"], value["shape"], value["data_offsets"]
    dtype = SAFETENSORS_DTYPES.get(code) if isinstance(code, str) else None
    if dtype is None:
        raise CheckpointError(
            f"{where} has dtype {_short(code)}, which mergekit_dpt does not support (supported: "
            f"{supported_dtypes()}); convert the tensor to a supported dtype"
        )
    if not isinstance(shape, list) or not _are_counts(shape):
        raise CheckpointError(f"{where} has an invalid shape {_short(shape)}; the file is corrupt")
    if not isinstance(offsets, list) or len(offsets) != 2 or not _are_counts(offsets):
        raise CheckpointError(f"{where} has invalid data_offsets {_short(offsets)}; the file is corrupt")
    return _Fields(dtype, tuple(shape), offsets[0], offsets[1])


def _short(value: object, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters (a hostile header may hold a megabyte in one field)."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


_INT = frozenset((int,))


def _are_counts(values: list[Any]) -> bool:
    """All plain non-negative ints (``bool`` excluded); C-level loops only."""
    return set(map(type, values)) <= _INT and (not values or min(values) >= 0)


_SPAN = operator.attrgetter("begin", "end")


def check_layout(entries: Mapping[str, Entry], data_len: int, path: Path) -> None:
    """Tensors must tile the data section exactly: from 0, without holes or overlaps, to its end."""
    position = 0
    ordered = sorted(entries.values(), key=_SPAN)
    for entry in ordered:
        if entry.begin != position:
            raise CheckpointError(
                f"{path}: tensor {entry.info.name!r} starts at data offset {entry.begin}, expected "
                f"{position} (tensors must be packed without holes or overlaps); the file is corrupt"
            )
        if entry.end > data_len:
            raise CheckpointError(
                f"{path} is truncated: tensor {entry.info.name!r} ends at data offset {entry.end} but the "
                f"data section has only {data_len} bytes; copy or download the file again"
            )
        position = entry.end
    if position != data_len:
        raise CheckpointError(
            f"{path} has {data_len - position} unexpected bytes after its last tensor; the file is corrupt"
        )


def encode_header(entries: Mapping[str, Entry], metadata: Mapping[str, str]) -> bytes:
    """The compact JSON of a header (``__metadata__`` first, then tensors by name)."""
    document: dict[str, Any] = {}
    if metadata:
        document[METADATA] = dict(metadata)
    for name in sorted(entries):
        entry = entries[name]
        document[name] = {
            "dtype": entry.info.code,
            "shape": list(entry.info.shape),
            "data_offsets": [entry.begin, entry.end],
        }
    return json.dumps(document, separators=(",", ":")).encode("utf-8")


def pack_header(json_bytes: bytes, reserved: int) -> bytes:
    """Length prefix plus JSON padded with spaces to ``reserved`` bytes (a multiple of 8)."""
    if reserved % 8 or len(json_bytes) > reserved:
        raise ValueError("reserved header size must be a multiple of 8 holding the JSON")
    return struct.pack("<Q", reserved) + json_bytes.ljust(reserved, b" ")


class SafetensorsFile:
    """A lazily read safetensors file: the header is parsed at open, tensor bytes on request.

    Reads use ``os.preadv`` on one descriptor (no mmap, safe across threads).
    """

    def __init__(self, path: Path, fd: int, header: Header) -> None:
        self.path = path
        self._fd = fd
        self._header = header
        self.infos: dict[str, TensorInfo] = {n: e.info for n, e in header.entries.items()}
        self.aliases: dict[str, str] = {}

    @classmethod
    def open(cls, path: Path) -> SafetensorsFile:
        """Open and validate ``path``; raises :class:`CheckpointError` naming it."""
        require_little_endian()
        fd = open_regular(path)  # a FIFO or device is refused before anything could block
        try:
            return cls(path, fd, _read_header(fd, path))
        except BaseException:
            os.close(fd)
            raise

    def metadata(self) -> dict[str, str]:
        return dict(self._header.metadata)

    def header_bytes(self) -> bytes:
        return self._header.raw

    def read_into(self, name: str, flat: torch.Tensor) -> None:
        """Read tensor ``name`` into ``flat``, a contiguous 1-D CPU tensor of its dtype and numel."""
        entry = self._header.entries[name]
        if entry.end > entry.begin:
            read_exact(self._fd, byte_view(flat), self._header.data_start + entry.begin, self.path)

    def read_range_into(self, name: str, start: int, flat: torch.Tensor) -> None:
        """Bytes ``[start, start + flat.nbytes)`` of tensor ``name`` into ``flat`` (contiguous, CPU)."""
        entry = self._header.entries[name]
        if flat.numel():
            read_exact(self._fd, byte_view(flat), self._header.data_start + entry.begin + start, self.path)

    def read_bytes(self, name: str, start: int, stop: int) -> bytes:
        """Raw bytes ``[start, stop)`` of tensor ``name``."""
        entry = self._header.entries[name]
        offset = self._header.data_start + entry.begin + start
        data = os.pread(self._fd, stop - start, offset)
        if len(data) != stop - start:
            raise CheckpointError(
                f"{self.path}: file ended at {offset + len(data)} bytes while reading tensor {name!r}; it was "
                "truncated or changed while open - copy or download it again"
            )
        return data

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __del__(self) -> None:  # a reader dropped without close() must not leak its descriptor
        if getattr(self, "_fd", -1) >= 0:
            self.close()


def _read_header(fd: int, path: Path) -> Header:
    file_size = os.fstat(fd).st_size
    prefix = os.pread(fd, 8, 0)
    length = header_length(prefix, file_size, path)
    raw_json = os.pread(fd, length, 8)
    data_start = 8 + length
    entries, metadata = parse_header(raw_json, file_size - data_start, path)
    return Header(entries, metadata, data_start, prefix + raw_json)
