"""Files that are missing, no checkpoint, truncated, corrupt or empty: clear CheckpointErrors at open."""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import pytest
import torch

from mergekit_dpt.errors import CheckpointError
from mergekit_dpt.io import open_checkpoint, save_file


def raw_safetensors(path: Path, header: dict[str, object], data: bytes, pad: int = 0) -> Path:
    """A hand-built safetensors file (no validation), for corrupt-file cases."""
    blob = json.dumps(header).encode() + b" " * pad
    path.write_bytes(struct.pack("<Q", len(blob)) + blob + data)
    return path


def entry(dtype: str, shape: list[int], begin: int, end: int) -> dict[str, object]:
    return {"dtype": dtype, "shape": shape, "data_offsets": [begin, end]}


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.safetensors"
    with pytest.raises(CheckpointError, match=re.escape(f"{path}: no such file or folder")):
        open_checkpoint(path)


def test_truncated_file_names_file_and_first_tensor_past_the_end(tmp_path: Path) -> None:
    path = tmp_path / "cut.safetensors"
    save_file({name: torch.ones(100) for name in ("a", "b", "c")}, path)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) - 600])  # c is 400 bytes: the cut lands inside b
    with pytest.raises(CheckpointError, match=re.escape(f"{path} is truncated: tensor 'b'")):
        open_checkpoint(path)


def test_file_cut_inside_its_header(tmp_path: Path) -> None:
    path = tmp_path / "cut.safetensors"
    save_file({"a": torch.ones(4)}, path)
    path.write_bytes(path.read_bytes()[:20])
    with pytest.raises(CheckpointError, match="truncated or not a safetensors file"):
        open_checkpoint(path)


@pytest.mark.parametrize(
    "content", [b"", b"short", b"hello, this is a text file and no checkpoint\n" * 4], ids=["empty", "short", "text"]
)
def test_text_file_renamed_safetensors(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "notes.safetensors"
    path.write_bytes(content)
    with pytest.raises(CheckpointError, match=re.escape(f"{path} is not a safetensors file")):
        open_checkpoint(path)


@pytest.mark.parametrize(
    ("header", "data", "message"),
    [
        ({"a": entry("C64", [1], 0, 8)}, b"\0" * 8, "dtype 'C64'"),
        ({"a": {"dtype": "F32", "shape": [1]}}, b"\0" * 4, "lacks dtype, shape or data_offsets"),
        ({"a": entry("F32", [2], 0, 4)}, b"\0" * 4, "need 8"),
        ({"a": entry("F32", [-1], 0, 4)}, b"\0" * 4, "invalid shape"),
        ({"a": entry("F32", [1], 4, 8)}, b"\0" * 8, "starts at data offset 4, expected 0"),
        ({"a": entry("F32", [1], 0, 4), "b": entry("F32", [1], 0, 4)}, b"\0" * 4, "'b' starts at data offset 0"),
        ({"a": entry("F32", [1], 0, 4)}, b"\0" * 6, "2 unexpected bytes"),
        ({"__metadata__": {"k": 1}, "a": entry("F32", [1], 0, 4)}, b"\0" * 4, "__metadata__"),
        ({"a": [1, 2]}, b"", "lacks dtype"),
    ],
)
def test_corrupt_headers(tmp_path: Path, header: dict[str, object], data: bytes, message: str) -> None:
    path = raw_safetensors(tmp_path / "bad.safetensors", header, data)
    with pytest.raises(CheckpointError, match=re.escape(message)) as caught:
        open_checkpoint(path)
    assert str(path) in str(caught.value)


def test_invalid_json_and_duplicate_keys(tmp_path: Path) -> None:
    path = tmp_path / "bad.safetensors"
    blob = b'{"a": {"dtype": "F32", '
    path.write_bytes(struct.pack("<Q", len(blob)) + blob)
    with pytest.raises(CheckpointError, match="corrupt safetensors header"):
        open_checkpoint(path)
    one = b'{"dtype":"U8","shape":[1],"data_offsets":[0,1]}'
    blob = b'{"a": ' + one + b', "a": ' + one + b"}"
    path.write_bytes(struct.pack("<Q", len(blob)) + blob + b"\0")
    with pytest.raises(CheckpointError, match="duplicate key 'a'"):
        open_checkpoint(path)


def test_padded_header_is_accepted(tmp_path: Path) -> None:
    path = raw_safetensors(tmp_path / "ok.safetensors", {"a": entry("U8", [2], 0, 2)}, b"\x01\x02", pad=13)
    with open_checkpoint(path) as ckpt:
        assert ckpt.get_tensor("a").tolist() == [1, 2]


def test_empty_safetensors_checkpoint(tmp_path: Path) -> None:
    path = raw_safetensors(tmp_path / "empty.safetensors", {"__metadata__": {"k": "v"}}, b"")
    with pytest.raises(CheckpointError, match=re.escape(f"{path} holds no tensors")):
        open_checkpoint(path)


def test_empty_torch_checkpoints(tmp_path: Path) -> None:
    for i, content in enumerate([{}, {"state_dict": {}, "epoch": 3}]):
        path = tmp_path / f"empty{i}.pt"
        torch.save(content, path)
        with pytest.raises(CheckpointError, match="holds no tensors"):
            open_checkpoint(path)


@pytest.mark.parametrize("suffix", [".pt", ".bin", ".ckpt", ".pth"])
def test_non_checkpoint_torch_files(tmp_path: Path, suffix: str) -> None:
    text = tmp_path / f"text{suffix}"
    text.write_text("not a checkpoint\n")
    garbage = tmp_path / f"garbage{suffix}"
    garbage.write_bytes(b"PK\x03\x04" + bytes(range(256)) * 4)
    for path in (text, garbage):
        with pytest.raises(CheckpointError, match=re.escape(f"{path} is not a PyTorch checkpoint")):
            open_checkpoint(path)


def test_unknown_extension_and_unrecognised_folder(tmp_path: Path) -> None:
    odd = tmp_path / "weights.npz"
    odd.write_bytes(b"x")
    with pytest.raises(CheckpointError, match=re.escape("unrecognised checkpoint file name; accepted: a .safetensors")):
        open_checkpoint(odd)
    with pytest.raises(CheckpointError, match=re.escape(f"{tmp_path} holds no checkpoint")) as caught:
        open_checkpoint(tmp_path)
    assert "pytorch_model.bin.index.json" in str(caught.value)
