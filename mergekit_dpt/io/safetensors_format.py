"""The safetensors file format: header parsing and validation, header encoding, a lazy file reader.

Layout (https://github.com/huggingface/safetensors): an 8-byte little-endian unsigned header length
``n``, ``n`` bytes of JSON (``{"name": {"dtype": "F32", "shape": [2, 3], "data_offsets": [b, e]}, ...,
"__metadata__": {"k": "v"}}``), then the data section; offsets are relative to its start (``8 + n``),
tensors are packed without holes, little-endian, row-major. The header is validated completely at
open time, so a truncated or corrupt file is reported before any merge starts.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from mergekit_dpt.errors import CheckpointError
from mergekit_dpt.io.info import SAFETENSORS_DTYPES, TensorInfo, supported_dtypes
from mergekit_dpt.io.rawio import byte_view, read_exact, require_little_endian

MAX_HEADER_SIZE = 100_000_000  # the limit of the reference implementation
METADATA = "__metadata__"


@dataclass(frozen=True)
class Entry:
    """One tensor of a safetensors header: its info and its byte range in the data section."""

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
    """Entries and metadata of a header's JSON bytes, validated against the data section length."""
    if not raw_json.startswith(b"{"):
        raise CheckpointError(f"{path} is not a safetensors file: its header is not a JSON object")
    try:
        document = json.loads(raw_json.decode("utf-8"), object_pairs_hook=_no_duplicates)
    except (UnicodeDecodeError, json.JSONDecodeError, ValueError) as exc:
        raise CheckpointError(f"{path} has a corrupt safetensors header ({exc}); copy it again") from exc
    if not isinstance(document, dict):
        raise CheckpointError(f"{path} is not a safetensors file: its header is not a JSON object")
    metadata = _parse_metadata(document.pop(METADATA, {}), path)
    entries = {name: _parse_entry(name, value, path) for name, value in document.items()}
    check_layout(entries, data_len, path)
    return entries, metadata


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    result: dict[str, Any] = {}
    for key, value in pairs:
        if key in result:
            raise ValueError(f"duplicate key {key!r}")
        result[key] = value
    return result


def _parse_metadata(value: object, path: Path) -> dict[str, str]:
    if not isinstance(value, dict) or not all(isinstance(v, str) for v in value.values()):
        raise CheckpointError(f"{path}: the safetensors __metadata__ must map strings to strings")
    return dict(value)


def _parse_entry(name: str, value: object, path: Path) -> Entry:
    where = f"{path}: tensor {name!r}"
    if not isinstance(value, dict) or not {"dtype", "shape", "data_offsets"} <= value.keys():
        raise CheckpointError(f"{where} lacks dtype, shape or data_offsets in the header; the file is corrupt")
    code, shape, offsets = value["dtype"], value["shape"], value["data_offsets"]
    if code not in SAFETENSORS_DTYPES:
        raise CheckpointError(
            f"{where} has dtype {code!r}, which mergekit_dpt does not support (supported: "
            f"{supported_dtypes()}); convert the tensor to a supported dtype"
        )
    if not isinstance(shape, list) or not all(_is_count(d) for d in shape):
        raise CheckpointError(f"{where} has an invalid shape {shape!r}; the file is corrupt")
    if not isinstance(offsets, list) or len(offsets) != 2 or not all(_is_count(o) for o in offsets):
        raise CheckpointError(f"{where} has invalid data_offsets {offsets!r}; the file is corrupt")
    info = TensorInfo(name, tuple(shape), SAFETENSORS_DTYPES[code])
    begin, end = offsets
    if end - begin != info.nbytes:
        raise CheckpointError(
            f"{where}: data_offsets {offsets} span {end - begin} bytes but dtype {code} and shape "
            f"{list(info.shape)} need {info.nbytes}; the file is corrupt"
        )
    return Entry(info, begin, end)


def _is_count(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def check_layout(entries: Mapping[str, Entry], data_len: int, path: Path) -> None:
    """Tensors must tile the data section exactly: from 0, without holes or overlaps, to its end."""
    position = 0
    ordered = sorted(entries.values(), key=lambda e: (e.begin, e.end))
    for entry in ordered:
        if entry.begin != position:
            raise CheckpointError(
                f"{path}: tensor {entry.info.name!r} starts at data offset {entry.begin}, expected "
                f"{position} (tensors must be packed without holes or overlaps); the file is corrupt"
            )
        position = entry.end
    for entry in ordered:
        if entry.end > data_len:
            raise CheckpointError(
                f"{path} is truncated: tensor {entry.info.name!r} ends at data offset {entry.end} but the "
                f"data section has only {data_len} bytes; copy or download the file again"
            )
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
        try:
            fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
        except OSError as exc:
            raise CheckpointError(f"cannot open {path}: {exc.strerror}") from exc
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

    def read_bytes(self, name: str, start: int, stop: int) -> bytes:
        """Raw bytes ``[start, stop)`` of tensor ``name``."""
        entry = self._header.entries[name]
        return os.pread(self._fd, stop - start, self._header.data_start + entry.begin + start)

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
