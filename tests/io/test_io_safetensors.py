"""Round trips through our safetensors writer and reader, and compatibility with the safetensors library."""

from __future__ import annotations

import json
import re
import struct
import sys
from pathlib import Path

import pytest
import safetensors
import safetensors.torch
import torch

from mergekit_dpt.errors import CheckpointError, KeyMismatchError, ParameterError
from mergekit_dpt.io import SAFETENSORS_DTYPES, TensorInfo, open_checkpoint, save_file
from tests.io.iohelpers import assert_same, user_metadata


def test_round_trip_every_dtype_and_shape(tmp_path: Path, tensors: dict[str, torch.Tensor]) -> None:
    path = tmp_path / "all.safetensors"
    assert save_file(tensors, path, {"note": "hi"}) == [path]
    with open_checkpoint(path) as ckpt:
        assert ckpt.format == "safetensors"
        assert ckpt.keys() == sorted(tensors)
        assert len(ckpt) == len(tensors) and "scalar" in ckpt and "nope" not in ckpt
        assert list(ckpt) == ckpt.keys()
        assert user_metadata(ckpt.metadata()) == {"note": "hi"}
        assert ckpt.files == [path]
        assert ckpt.aliases == {}
        for name, expected in tensors.items():
            assert ckpt.info(name) == TensorInfo.of(name, expected)
            assert ckpt.shape(name) == tuple(expected.shape)
            assert ckpt.dtype(name) == expected.dtype
            assert_same(ckpt.get_tensor(name), expected)
        assert ckpt.num_params() == sum(t.numel() for t in tensors.values())


def test_every_safetensors_dtype_is_covered(tensors: dict[str, torch.Tensor]) -> None:
    assert {t.dtype for t in tensors.values()} == set(SAFETENSORS_DTYPES.values())
    assert {"F64", "F32", "F16", "BF16", "I64", "I32", "I16", "I8", "U8", "BOOL"} <= set(SAFETENSORS_DTYPES)


def test_output_reads_with_the_safetensors_library(tmp_path: Path, tensors: dict[str, torch.Tensor]) -> None:
    path = tmp_path / "x.safetensors"
    save_file(tensors, path, {"k": "v"})
    loaded = safetensors.torch.load_file(path)
    assert loaded.keys() == tensors.keys()
    for name, expected in tensors.items():
        assert_same(loaded[name], expected)
    with safetensors.safe_open(path, framework="pt") as f:
        assert user_metadata(f.metadata()) == {"k": "v"}
        assert_same(f.get_tensor("t.bf16"), tensors["t.bf16"])


def test_reads_files_of_the_safetensors_library(tmp_path: Path, tensors: dict[str, torch.Tensor]) -> None:
    path = tmp_path / "lib.safetensors"
    safetensors.torch.save_file(tensors, path, metadata={"format": "pt"})
    with open_checkpoint(path) as ckpt:
        assert user_metadata(ckpt.metadata()) == {"format": "pt"}
        for name, expected in tensors.items():
            assert_same(ckpt.get_tensor(name), expected)


def test_header_is_aligned_and_tensors_start_at_multiples_of_their_size(
    tmp_path: Path, tensors: dict[str, torch.Tensor]
) -> None:
    path = tmp_path / "a.safetensors"
    save_file(tensors, path)
    raw = path.read_bytes()
    (length,) = struct.unpack("<Q", raw[:8])
    assert (8 + length) % 8 == 0
    header = json.loads(raw[8 : 8 + length])
    header.pop("__metadata__", None)
    for name, entry in header.items():
        begin = entry["data_offsets"][0]
        assert begin % tensors[name].element_size() == 0, name


def test_out_buffer_is_filled_and_reused(tmp_path: Path) -> None:
    a, b = torch.randn(4, 5), torch.randn(3)
    path = tmp_path / "o.safetensors"
    save_file({"a": a, "b": b}, path)
    buffer = torch.empty(32)
    with open_checkpoint(path) as ckpt:
        got_a = ckpt.get_tensor("a", out=buffer)
        assert got_a.shape == (4, 5) and torch.equal(got_a, a)
        assert got_a.data_ptr() == buffer.data_ptr()
        got_b = ckpt.get_tensor("b", out=buffer)
        assert torch.equal(got_b, b) and got_b.data_ptr() == buffer.data_ptr()
        with pytest.raises(ParameterError, match="at least 20 elements"):
            ckpt.get_tensor("a", out=torch.empty(19))
        with pytest.raises(ParameterError, match="dtype"):
            ckpt.get_tensor("a", out=torch.empty(32, dtype=torch.float16))
        with pytest.raises(ParameterError, match="1-D"):
            ckpt.get_tensor("a", out=torch.empty(4, 8))


def test_get_tensor_returns_fresh_writable_memory(tmp_path: Path) -> None:
    path = tmp_path / "f.safetensors"
    save_file({"w": torch.ones(1000)}, path)
    with open_checkpoint(path) as ckpt:
        first, second = ckpt.get_tensor("w"), ckpt.get_tensor("w")
        assert first.untyped_storage().data_ptr() != second.untyped_storage().data_ptr()
        first.add_(1)
        assert torch.equal(second, torch.ones(1000))
        assert torch.equal(ckpt.get_tensor("w"), torch.ones(1000))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/maps")
def test_reader_never_maps_the_file(tmp_path: Path) -> None:
    path = tmp_path / "nomap.safetensors"
    save_file({"w": torch.randn(64, 64)}, path)
    with open_checkpoint(path) as ckpt:
        ckpt.get_tensor("w")
        ckpt.fingerprint()
        assert str(path) not in Path("/proc/self/maps").read_text()


def test_info_lookup_errors(tmp_path: Path) -> None:
    path = tmp_path / "k.safetensors"
    save_file({"layer.weight": torch.ones(2)}, path)
    ckpt = open_checkpoint(path)
    with pytest.raises(KeyMismatchError, match=re.escape("did you mean 'layer.weight'")) as caught:
        ckpt.info("layer.weigth")
    assert caught.value.missing == ("layer.weigth",)
    ckpt.close()
    ckpt.close()
    with pytest.raises(CheckpointError, match="closed"):
        ckpt.get_tensor("layer.weight")


def test_fingerprint_depends_on_data_and_header_sha_on_metadata(tmp_path: Path) -> None:
    base = {"a": torch.zeros(10_000), "b": torch.ones(3)}
    changed_middle = {"a": base["a"].clone(), "b": base["b"]}
    changed_middle["a"][5000] = 1.0
    paths = [tmp_path / f"{i}.safetensors" for i in range(4)]
    save_file(base, paths[0], {"m": "1"})
    save_file(base, paths[1], {"m": "2"})
    save_file(changed_middle, paths[2], {"m": "1"})
    save_file({"a": base["a"], "c": base["b"]}, paths[3], {"m": "1"})
    prints, headers = [], []
    for path in paths:
        with open_checkpoint(path) as ckpt:
            prints.append(ckpt.fingerprint())
            headers.append(ckpt.header_sha256())
    assert prints[0] == prints[1] and prints[0] != prints[2] and prints[0] != prints[3]
    assert headers[0] != headers[1] and headers[0] == headers[2]


def test_fingerprint_is_the_same_across_formats(tmp_path: Path) -> None:
    sd = {"a": torch.randn(50, 50), "b": torch.arange(7)}
    torch.save(sd, tmp_path / "m.pt")
    save_file(sd, tmp_path / "m.safetensors")
    save_file(sd, tmp_path / "sharded", max_shard_size=100)
    prints = set()
    for name in ("m.pt", "m.safetensors", "sharded"):
        with open_checkpoint(tmp_path / name) as ckpt:
            prints.add(ckpt.fingerprint())
    assert len(prints) == 1
