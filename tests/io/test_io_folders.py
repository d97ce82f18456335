"""Hugging Face folder layouts: single files, safetensors and PyTorch shard indexes."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import safetensors.torch
import torch

from mergekit_dpt.errors import CheckpointError
from mergekit_dpt.io import open_checkpoint, save_file, side_files


def shards() -> list[dict[str, torch.Tensor]]:
    return [{"a.weight": torch.randn(2, 3), "b.weight": torch.randn(3)}, {"c.weight": torch.arange(5)}]


def write_index(folder: Path, name: str, weight_map: dict[str, str]) -> Path:
    index = folder / name
    index.write_text(json.dumps({"metadata": {"total_size": 0}, "weight_map": weight_map}))
    return index


def hf_safetensors_folder(folder: Path) -> dict[str, torch.Tensor]:
    folder.mkdir()
    weight_map, everything = {}, {}
    for i, part in enumerate(shards(), start=1):
        name = f"model-{i:05d}-of-00002.safetensors"
        safetensors.torch.save_file(part, folder / name, metadata={"format": "pt"})
        weight_map.update(dict.fromkeys(part, name))
        everything.update(part)
    write_index(folder, "model.safetensors.index.json", weight_map)
    (folder / "config.json").write_text("{}")
    return everything


def hf_torch_folder(folder: Path) -> dict[str, torch.Tensor]:
    folder.mkdir()
    weight_map, everything = {}, {}
    for i, part in enumerate(shards(), start=1):
        name = f"pytorch_model-{i:05d}-of-00002.bin"
        torch.save(part, folder / name)
        weight_map.update(dict.fromkeys(part, name))
        everything.update(part)
    write_index(folder, "pytorch_model.bin.index.json", weight_map)
    return everything


def check(path: Path, expected: dict[str, torch.Tensor], fmt: str, n_files: int) -> None:
    with open_checkpoint(path) as ckpt:
        assert ckpt.format == fmt
        assert ckpt.keys() == sorted(expected)
        assert len(ckpt.files) == n_files
        for name, tensor in expected.items():
            assert torch.equal(ckpt.get_tensor(name), tensor)


def test_sharded_safetensors_folder(tmp_path: Path) -> None:
    expected = hf_safetensors_folder(tmp_path / "hf")
    check(tmp_path / "hf", expected, "safetensors-sharded", 3)
    check(tmp_path / "hf" / "model.safetensors.index.json", expected, "safetensors-sharded", 3)
    with open_checkpoint(tmp_path / "hf") as ckpt:
        assert ckpt.metadata() == {"format": "pt"}
        assert ckpt.files[-1].name == "model.safetensors.index.json"


def test_sharded_pytorch_folder(tmp_path: Path) -> None:
    expected = hf_torch_folder(tmp_path / "hf")
    check(tmp_path / "hf", expected, "torch-sharded", 3)
    check(tmp_path / "hf" / "pytorch_model.bin.index.json", expected, "torch-sharded", 3)


def test_single_file_folders_prefer_safetensors(tmp_path: Path) -> None:
    sd = shards()[0]
    torch.save(sd, tmp_path / "pytorch_model.bin")
    check(tmp_path, sd, "torch", 1)
    save_file(sd, tmp_path / "model.safetensors")
    check(tmp_path, sd, "safetensors", 1)


def test_folder_with_exactly_one_safetensors_file(tmp_path: Path) -> None:
    sd = shards()[0]
    save_file(sd, tmp_path / "adapter.safetensors")
    check(tmp_path, sd, "safetensors", 1)
    save_file(sd, tmp_path / "other.safetensors")
    with pytest.raises(CheckpointError, match=r"several \.safetensors files .*'adapter\.safetensors'"):
        open_checkpoint(tmp_path)


def test_index_naming_a_missing_shard(tmp_path: Path) -> None:
    hf_safetensors_folder(tmp_path / "hf")
    (tmp_path / "hf" / "model-00002-of-00002.safetensors").unlink()
    with pytest.raises(CheckpointError, match=r"do not exist .*'model-00002-of-00002\.safetensors'"):
        open_checkpoint(tmp_path / "hf")


def test_shard_missing_a_tensor_of_the_index(tmp_path: Path) -> None:
    hf_safetensors_folder(tmp_path / "hf")
    index = tmp_path / "hf" / "model.safetensors.index.json"
    document = json.loads(index.read_text())
    document["weight_map"]["ghost.weight"] = "model-00001-of-00002.safetensors"
    index.write_text(json.dumps(document))
    with pytest.raises(CheckpointError, match=re.escape("lacks tensor(s) that")) as caught:
        open_checkpoint(tmp_path / "hf")
    assert "'ghost.weight'" in str(caught.value) and "model-00001-of-00002.safetensors" in str(caught.value)


def test_shard_tensors_missing_from_the_index_are_ignored_with_a_warning(tmp_path: Path) -> None:
    hf_safetensors_folder(tmp_path / "hf")
    index = tmp_path / "hf" / "model.safetensors.index.json"
    document = json.loads(index.read_text())
    del document["weight_map"]["b.weight"]
    index.write_text(json.dumps(document))
    with pytest.warns(UserWarning, match="not listed"), open_checkpoint(tmp_path / "hf") as ckpt:
        assert ckpt.keys() == ["a.weight", "c.weight"]


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("{not json", "cannot read the index"),
        (json.dumps({"metadata": {}}), "no valid 'weight_map'"),
        (json.dumps({"weight_map": {}}), "lists no tensors"),
        (json.dumps({"weight_map": {"a": "../x.safetensors"}}), "outside its folder"),
    ],
)
def test_broken_index_files(tmp_path: Path, content: str, message: str) -> None:
    (tmp_path / "model.safetensors.index.json").write_text(content)
    with pytest.raises(CheckpointError, match=re.escape(message)):
        open_checkpoint(tmp_path)


def test_side_files_lists_the_non_weight_files(tmp_path: Path) -> None:
    hf_safetensors_folder(tmp_path / "hf")
    for name in ("tokenizer.json", "generation_config.json", ".hidden", "training_args.bin"):
        (tmp_path / "hf" / name).write_text("x")
    (tmp_path / "hf" / "sub").mkdir()
    assert [p.name for p in side_files(tmp_path / "hf")] == [
        "config.json",
        "generation_config.json",
        "tokenizer.json",
    ]
