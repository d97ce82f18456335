"""Broken safetensors files, through ``inspect``, ``analyze`` and ``merge``: one ``Error:`` line naming the
file (and the tensor), exit 1, no traceback, nothing written, inputs unchanged."""

from __future__ import annotations

import struct
from collections.abc import Callable
from pathlib import Path

import pytest

from mergekit_dpt.errors import CheckpointError
from mergekit_dpt.io import open_checkpoint
from tests.adversarial.hostile import Good, assert_refused_everywhere, entry, good_inputs, raw_safetensors, valid_file

F32x4 = 16  # bytes of an F32 tensor of shape [4]


@pytest.fixture
def good(tmp_path: Path) -> Good:
    return good_inputs(tmp_path / "good")


def _truncated(path: Path) -> Path:
    valid_file(path)
    raw = path.read_bytes()
    path.write_bytes(raw[:-20])  # head.b (12 bytes) and part of the tensor before it
    return path


def _empty(path: Path) -> Path:
    path.write_bytes(b"")
    return path


def _duplicate_names(path: Path) -> Path:
    one = b'{"dtype":"F32","shape":[4],"data_offsets":[0,16]}'
    return raw_safetensors(path, b'{"layers.0.w": ' + one + b', "layers.0.w": ' + one + b"}", b"\0" * F32x4)


# name -> (builder, what the Error: line must name besides the file)
CASES: dict[str, tuple[Callable[[Path], Path], tuple[str, ...]]] = {
    "truncated data": (_truncated, ("is truncated", "tensor 'layers.")),
    "header length 2**63": (lambda p: raw_safetensors(p, {"a": entry("F32", [4], 0, 16)}, b"\0" * 16, 2**63),
                            ("header length of 9223372036854775808",)),
    "header longer than the file": (lambda p: raw_safetensors(p, {"a": entry("F32", [4], 0, 16)}, b"", 4096),
                                    ("truncated or not a safetensors file",)),
    "overlapping offsets": (lambda p: raw_safetensors(
        p, {"a": entry("F32", [4], 0, 16), "b": entry("F32", [4], 8, 24)}, b"\0" * 24), ("tensor 'b'", "overlaps")),
    "hole between tensors": (lambda p: raw_safetensors(
        p, {"a": entry("F32", [4], 0, 16), "b": entry("F32", [4], 24, 40)}, b"\0" * 40), ("tensor 'b'", "holes")),
    "unknown dtype": (lambda p: raw_safetensors(p, {"w": entry("C64", [4], 0, 32)}, b"\0" * 32),
                      ("tensor 'w'", "dtype 'C64'")),
    "dtype not a string": (lambda p: raw_safetensors(p, {"w": entry([1], [4], 0, 16)}, b"\0" * 16),
                           ("tensor 'w'", "dtype [1]")),
    "negative shape": (lambda p: raw_safetensors(p, {"w": entry("F32", [-4], 0, 16)}, b"\0" * 16),
                       ("tensor 'w'", "invalid shape [-4]")),
    "boolean shape": (lambda p: raw_safetensors(p, {"w": entry("F32", [True], 0, 4)}, b"\0" * 4),
                      ("tensor 'w'", "invalid shape [True]")),
    "shape and offsets disagree": (lambda p: raw_safetensors(p, {"w": entry("F32", [5], 0, 16)}, b"\0" * 16),
                                   ("tensor 'w'", "span 16 bytes", "need 20")),
    "duplicate tensor names": (_duplicate_names, ("duplicate key 'layers.0.w'",)),
    "metadata value not a string": (lambda p: raw_safetensors(
        p, {"__metadata__": {"k": 1}, "w": entry("F32", [4], 0, 16)}, b"\0" * 16), ("__metadata__",)),
    "header is a JSON array": (lambda p: raw_safetensors(p, b"[1, 2]"), ("not a JSON object",)),
    "header is not JSON": (lambda p: raw_safetensors(p, b"{this is not json}"), ("corrupt safetensors header",)),
    "header is not UTF-8": (lambda p: raw_safetensors(p, b'{"\xff": 1}'), ("not UTF-8",)),
    "zero-byte file": (_empty, ("only 0 bytes",)),
    "entry not an object": (lambda p: raw_safetensors(p, {"w": [1, 2]}), ("tensor 'w'", "lacks dtype")),
    "bytes after the last tensor": (lambda p: raw_safetensors(p, {"w": entry("F32", [4], 0, 16)}, b"\0" * 20),
                                    ("4 unexpected bytes",)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_broken_safetensors_is_one_error_line_in_every_command(tmp_path: Path, good: Good, case: str) -> None:
    build, names = CASES[case]
    bad = build(tmp_path / "bad.safetensors")
    assert_refused_everywhere(bad, good, tmp_path, bad, *names)


@pytest.mark.parametrize("case", list(CASES))
def test_broken_safetensors_is_a_checkpoint_error(tmp_path: Path, case: str) -> None:
    build, names = CASES[case]
    bad = build(tmp_path / "bad.safetensors")
    with pytest.raises(CheckpointError) as caught:
        open_checkpoint(bad)
    for name in (str(bad), *names):
        assert name in str(caught.value)


def test_folder_named_like_a_file(tmp_path: Path, good: Good) -> None:
    folder = tmp_path / "model.safetensors"
    folder.mkdir()
    assert_refused_everywhere(folder, good, tmp_path, folder, "holds no checkpoint")


def test_folder_where_the_hf_weights_file_should_be(tmp_path: Path, good: Good) -> None:
    (tmp_path / "hf" / "model.safetensors").mkdir(parents=True)
    assert_refused_everywhere(tmp_path / "hf", good, tmp_path, tmp_path / "hf" / "model.safetensors", "is a folder")


def test_missing_file(tmp_path: Path, good: Good) -> None:
    assert_refused_everywhere(tmp_path / "nope.safetensors", good, tmp_path, "nope.safetensors", "no such file")


def test_a_header_exactly_8_bytes_long_prefix_only(tmp_path: Path, good: Good) -> None:
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(struct.pack("<Q", 2))
    assert_refused_everywhere(bad, good, tmp_path, bad, "truncated or not a safetensors file")


def test_file_cut_while_open_is_an_error_not_short_data(tmp_path: Path) -> None:
    path = valid_file(tmp_path / "m.safetensors")
    with open_checkpoint(path) as ckpt:
        size = path.stat().st_size
        with open(path, "r+b") as f:
            f.truncate(size - 8)
        with pytest.raises(CheckpointError, match="truncated or changed while open") as caught:
            ckpt.fingerprint()
        assert str(path) in str(caught.value)
        with pytest.raises(CheckpointError, match="truncated or changed while open"):
            ckpt.get_tensor("layers.1.w")
