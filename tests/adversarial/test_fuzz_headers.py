"""Property: whatever bytes a mutated safetensors file holds, reading it either works or raises one of
our errors (the CLI: exit 1, one ``Error:`` line naming the file), never another exception.

Mutations start from a small valid file: byte flips, inserts and deletes in the header or the data,
a rewritten length prefix, a truncation, or a header entry's field replaced by arbitrary JSON.
Deterministic (``derandomize``) so CI sees the same 500 examples every run.
"""

from __future__ import annotations

import json
import struct
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mergekit_dpt.errors import MergekitDPTError
from mergekit_dpt.io import open_checkpoint, save_file
from tests.adversarial.contract import assert_user_error, cli

JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats(allow_nan=False) | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=8,
)


def _valid_file() -> bytes:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "seed.safetensors"
        tensors = {"a.weight": torch.arange(6, dtype=torch.float32).view(2, 3),
                   "b.bias": torch.ones(3, dtype=torch.bfloat16),
                   "c.count": torch.tensor(7, dtype=torch.int64), "d.empty": torch.empty(0, 2)}
        save_file(tensors, path, {"note": "seed"})
        return path.read_bytes()


SEED = _valid_file()
HEADER_END = 8 + struct.unpack("<Q", SEED[:8])[0]


@st.composite
def byte_edit(draw: st.DrawFn, blob: bytes) -> bytes:
    kind = draw(st.sampled_from(["flip", "insert", "delete", "prefix", "truncate"]))
    in_header = draw(st.booleans())
    low, high = (8, HEADER_END) if in_header else (HEADER_END, max(HEADER_END, len(blob)))
    pos = draw(st.integers(min(low, len(blob)), max(min(high, len(blob)), min(low, len(blob)))))
    if kind == "flip" and pos < len(blob):
        return blob[:pos] + bytes([blob[pos] ^ draw(st.integers(1, 255))]) + blob[pos + 1 :]
    if kind == "insert":
        return blob[:pos] + draw(st.binary(min_size=1, max_size=8)) + blob[pos:]
    if kind == "delete":
        return blob[:pos] + blob[pos + draw(st.integers(1, 8)) :]
    if kind == "prefix":
        length = draw(st.sampled_from([0, 1, 2, 7, HEADER_END - 9, HEADER_END - 7, 2**63, 2**64 - 1])
                      | st.integers(0, 2 * len(blob)))
        return struct.pack("<Q", length) + blob[8:]
    return blob[:pos]


@st.composite
def json_edit(draw: st.DrawFn, blob: bytes) -> bytes:
    """Replace one field of one entry (or the metadata, or a whole entry) by arbitrary JSON."""
    length = struct.unpack("<Q", blob[:8])[0]
    header = json.loads(blob[8 : 8 + length])
    name = draw(st.sampled_from(sorted(header)))
    value = draw(JSON)
    if isinstance(header[name], dict) and header[name] and draw(st.booleans()):
        field = draw(st.sampled_from(sorted(header[name])))
        header[name][field] = value
    else:
        header[name] = value
    raw = json.dumps(header).encode()
    return struct.pack("<Q", len(raw)) + raw + blob[8 + length :]


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    blob = draw(json_edit(SEED)) if draw(st.booleans()) else SEED
    for _ in range(draw(st.integers(1 if blob is SEED else 0, 3))):
        blob = draw(byte_edit(blob))
    return blob


@pytest.fixture(scope="module")
def folder() -> Iterator[Path]:
    with tempfile.TemporaryDirectory() as name:
        yield Path(name)


def _read_everything(path: Path) -> None:
    with open_checkpoint(path) as ckpt:
        ckpt.metadata()
        for key in ckpt.keys():
            ckpt.get_tensor(key)
        ckpt.fingerprint()


@settings(max_examples=500, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(blob=mutated())
def test_mutated_safetensors_is_read_or_refused_cleanly(folder: Path, blob: bytes) -> None:
    path = folder / "fuzz.safetensors"
    path.write_bytes(blob)
    try:
        _read_everything(path)
        api_ok = True
    except MergekitDPTError as exc:
        assert str(path) in str(exc), exc
        api_ok = False
    outcome = cli("inspect", "--no-tensors", path)
    if outcome.exit_code == 0 and api_ok:
        return
    assert_user_error(outcome, path)
