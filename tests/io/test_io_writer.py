"""CheckpointWriter and save_file: planning, sharding, metadata, spec checks, copied files."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import safetensors
import torch

from mergekit_dpt.errors import OutputError, ParameterError
from mergekit_dpt.io import CheckpointWriter, TensorInfo, open_checkpoint, save_file
from mergekit_dpt.io.plan import assign_shards, data_layout, reserve_size, shard_names
from tests.io.iohelpers import leftovers, user_metadata


def infos(sizes: dict[str, int]) -> list[TensorInfo]:
    return [TensorInfo(name, (n,), torch.uint8) for name, n in sizes.items()]


def test_assign_shards_greedy_in_name_order() -> None:
    specs = infos({"d": 30, "a": 40, "c": 100, "b": 50})
    groups = assign_shards(specs, 100)
    assert [[i.name for i in g] for g in groups] == [["a", "b"], ["c"], ["d"]]
    assert [[i.name for i in g] for g in assign_shards(specs, None)] == [["a", "b", "c", "d"]]
    assert [[i.name for i in g] for g in assign_shards(specs, 10)] == [["a"], ["b"], ["c"], ["d"]]


def test_shard_names_and_layout() -> None:
    assert shard_names(1) == ["model.safetensors"]
    assert shard_names(3)[1] == "model-00002-of-00003.safetensors"
    specs = [TensorInfo("a", (3,), torch.bool), TensorInfo("b", (2,), torch.float64), TensorInfo("c", (), torch.int16)]
    layout = data_layout(specs)
    assert [(e.begin, e.end) for e in (layout["b"], layout["c"], layout["a"])] == [(0, 16), (16, 18), (18, 21)]
    assert reserve_size(10) % 8 == 0 and reserve_size(10) >= 10 + 8192


def test_sharded_round_trip_and_index(tmp_path: Path) -> None:
    tensors = {f"layer.{i}.weight": torch.full((10,), float(i)) for i in range(5)}  # 40 bytes each
    tensors["big"] = torch.zeros(100)  # 400 bytes: larger than the limit, its own shard
    out = tmp_path / "merged"
    files = save_file(tensors, out, {"k": "v"}, max_shard_size=100)
    names = [f"model-0000{i}-of-00004.safetensors" for i in range(1, 5)]
    assert [p.name for p in files] == [*names, "model.safetensors.index.json"]
    index = json.loads((out / "model.safetensors.index.json").read_text())
    assert index["metadata"] == {"total_size": 5 * 40 + 400}
    assert index["weight_map"] == {
        "big": names[0],
        "layer.0.weight": names[1],
        "layer.1.weight": names[1],
        "layer.2.weight": names[2],
        "layer.3.weight": names[2],
        "layer.4.weight": names[3],
    }
    for name in names:
        with safetensors.safe_open(out / name, framework="pt") as f:
            assert user_metadata(f.metadata()) == {"k": "v"}
    with open_checkpoint(out) as ckpt:
        assert ckpt.format == "safetensors-sharded"
        for name, tensor in tensors.items():
            assert torch.equal(ckpt.get_tensor(name), tensor)
    assert leftovers(tmp_path) == []


def test_folder_without_limit_is_one_model_file(tmp_path: Path) -> None:
    files = save_file({"a": torch.ones(3)}, tmp_path / "out", max_shard_size="1GB")
    assert files == [tmp_path / "out" / "model.safetensors"]


def test_single_file_that_needs_shards_is_refused(tmp_path: Path) -> None:
    with pytest.raises(OutputError, match="pass a folder path"):
        save_file({"a": torch.ones(100), "b": torch.ones(100)}, tmp_path / "x.safetensors", max_shard_size=500)
    with pytest.raises(OutputError, match="pass a folder path"):
        save_file({"a": torch.ones(200)}, tmp_path / "x.safetensors", max_shard_size=500)
    save_file({"a": torch.ones(100)}, tmp_path / "x.safetensors", max_shard_size=500)
    assert [p.name for p in tmp_path.iterdir()] == ["x.safetensors"]


def test_streaming_writes_in_any_order(tmp_path: Path) -> None:
    tensors = {"z": torch.randn(4, 4), "a": torch.arange(6, dtype=torch.int64), "m": torch.randn(3).bfloat16()}
    specs = [TensorInfo.of(n, t) for n, t in tensors.items()]
    path = tmp_path / "s.safetensors"
    with CheckpointWriter(path, specs, {"a": "1"}) as writer:
        for name in ("m", "z", "a"):
            writer.write(name, tensors[name])
        assert not path.exists()
    assert writer.files == [path]
    with open_checkpoint(path) as ckpt:
        for name, tensor in tensors.items():
            assert torch.equal(ckpt.get_tensor(name), tensor)


def test_late_metadata_update(tmp_path: Path) -> None:
    path = tmp_path / "m.safetensors"
    with CheckpointWriter(path, [TensorInfo("w", (2,), torch.float32)], {"a": "1"}) as writer:
        writer.write("w", torch.ones(2))
        writer.update_metadata({"b": "2", "a": "3"})
    with open_checkpoint(path) as ckpt:
        assert user_metadata(ckpt.metadata()) == {"a": "3", "b": "2"}
    with pytest.raises(OutputError, match="committed"):
        writer.update_metadata({"c": "4"})


@pytest.mark.parametrize("target", ["big.safetensors", "folder"])
def test_metadata_overflowing_the_reserved_header(tmp_path: Path, target: str) -> None:
    tensors = {"a": torch.randn(1000), "b": torch.arange(10)}
    huge = "x" * 100_000
    path = tmp_path / target
    with CheckpointWriter(path, [TensorInfo.of(n, t) for n, t in tensors.items()]) as writer:
        writer.write("a", tensors["a"])
        writer.update_metadata({"huge": huge})
        writer.write("b", tensors["b"])
    file = path if target.endswith(".safetensors") else path / "model.safetensors"
    with safetensors.safe_open(file, framework="pt") as f:
        assert user_metadata(f.metadata()) == {"huge": huge}
        assert torch.equal(f.get_tensor("a"), tensors["a"])
    with open_checkpoint(path) as ckpt:
        assert torch.equal(ckpt.get_tensor("b"), tensors["b"])
    assert leftovers(tmp_path) == [] and (target.endswith(".safetensors") or leftovers(path) == [])


def test_spec_checks(tmp_path: Path) -> None:
    specs = [TensorInfo("w", (2, 3), torch.float32), TensorInfo("v", (1,), torch.float16)]
    with CheckpointWriter(tmp_path / "x.safetensors", specs) as writer:
        with pytest.raises(ParameterError, match=re.escape("dtype torch.float64 and shape [2, 3]")):
            writer.write("w", torch.zeros(2, 3, dtype=torch.float64))
        with pytest.raises(ParameterError, match=re.escape("shape [3, 2]")):
            writer.write("w", torch.zeros(3, 2))
        with pytest.raises(ParameterError, match="not among the writer's specs"):
            writer.write("u", torch.zeros(1))
        writer.write("w", torch.zeros(2, 3))
        with pytest.raises(ParameterError, match="already written"):
            writer.write("w", torch.zeros(2, 3))
        writer.write("v", torch.zeros(1, dtype=torch.float16))


def test_commit_lists_the_tensors_never_written(tmp_path: Path) -> None:
    specs = [TensorInfo(n, (1,), torch.float32) for n in ("a", "b", "c")]
    path = tmp_path / "x.safetensors"
    never = re.escape("2 tensor(s) were never written: 'b', 'c'")
    with pytest.raises(OutputError, match=never), CheckpointWriter(path, specs) as writer:
        writer.write("a", torch.ones(1))
    assert list(tmp_path.iterdir()) == []


def test_bad_specs_and_use_outside_with(tmp_path: Path) -> None:
    with pytest.raises(OutputError, match="no tensors to write"):
        CheckpointWriter(tmp_path / "x.safetensors", [])
    with pytest.raises(ParameterError, match="appears twice"):
        CheckpointWriter(tmp_path / "x.safetensors", [TensorInfo("a", (1,), torch.float32)] * 2)
    with pytest.raises(ParameterError, match="strings to strings"):
        CheckpointWriter(tmp_path / "x.safetensors", [TensorInfo("a", (1,), torch.float32)], {"k": 1})  # type: ignore[dict-item]
    writer = CheckpointWriter(tmp_path / "x.safetensors", [TensorInfo("a", (1,), torch.float32)])
    with pytest.raises(OutputError, match="use `with CheckpointWriter"):
        writer.write("a", torch.ones(1))
    with pytest.raises(ParameterError, match="not supported"):
        TensorInfo("c", (1,), torch.complex64)


def test_save_file_leaves_the_callers_dict_alone(tmp_path: Path) -> None:
    param = torch.nn.Parameter(torch.randn(4, 3))
    tensors = {"t": param.t(), "p": param, "s": torch.arange(10)[::2]}
    before = {k: (v.data_ptr(), v.stride(), v.requires_grad) for k, v in tensors.items()}
    save_file(tensors, tmp_path / "x.safetensors")
    assert list(tensors) == ["t", "p", "s"]
    assert {k: (v.data_ptr(), v.stride(), v.requires_grad) for k, v in tensors.items()} == before
    with open_checkpoint(tmp_path / "x.safetensors") as ckpt:
        for name, tensor in tensors.items():
            assert torch.equal(ckpt.get_tensor(name), tensor.detach())


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ([1.0, 2.0], "not a torch.Tensor"),
        (torch.zeros(2, dtype=torch.complex64), "not supported"),
        (torch.eye(2).to_sparse(), "sparse"),
        (torch.empty(2, device="meta"), "meta device"),
    ],
)
def test_save_file_refuses_what_it_cannot_write(tmp_path: Path, value: object, message: str) -> None:
    with pytest.raises(ParameterError, match=message):
        save_file({"x": value}, tmp_path / "x.safetensors")  # type: ignore[dict-item]
    assert list(tmp_path.iterdir()) == []


def test_copy_files_and_replacing_our_own_folder(tmp_path: Path) -> None:
    base = tmp_path / "base"
    base.mkdir()
    (base / "config.json").write_text('{"hidden": 4}')
    (base / "tokenizer.json").write_text("{}")
    out = tmp_path / "out"
    copies = [base / "config.json", base / "tokenizer.json"]
    save_file({"a": torch.ones(100), "b": torch.ones(100)}, out, max_shard_size=400, copy_files=copies)
    assert sorted(p.name for p in out.iterdir()) == [
        "config.json",
        "model-00001-of-00002.safetensors",
        "model-00002-of-00002.safetensors",
        "model.safetensors.index.json",
        "tokenizer.json",
    ]
    assert (out / "config.json").read_text() == '{"hidden": 4}'
    save_file({"a": torch.zeros(3)}, out, copy_files=copies)  # one shard now: old shards must go
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "model.safetensors", "tokenizer.json"]
    with open_checkpoint(out) as ckpt:
        assert ckpt.keys() == ["a"]
    assert leftovers(tmp_path) == []


def test_copy_file_problems(tmp_path: Path) -> None:
    (tmp_path / "model.safetensors.index.json").write_text("{}")
    with pytest.raises(OutputError, match=r"missing: .*names of checkpoint files"):
        save_file(
            {"a": torch.ones(1)},
            tmp_path / "out",
            copy_files=[tmp_path / "nope.json", tmp_path / "model.safetensors.index.json"],
        )
    with pytest.raises(OutputError, match="single file"):
        save_file({"a": torch.ones(1)}, tmp_path / "o.safetensors", copy_files=[tmp_path / "nope.json"])


def test_folder_holding_foreign_files_is_not_replaced(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    foreign = "it holds 'notes.txt', which is not part of a mergekit_dpt output"
    with pytest.raises(OutputError, match=re.escape(foreign)):
        save_file({"a": torch.ones(1)}, out)
    assert (out / "notes.txt").read_text() == "mine" and sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="a file of that name exists"):
        save_file({"a": torch.ones(1)}, tmp_path / "file")
    (tmp_path / "dir.safetensors").mkdir()
    with pytest.raises(OutputError, match="a folder of that name exists"):
        save_file({"a": torch.ones(1)}, tmp_path / "dir.safetensors")


def test_missing_parent_folders_are_created(tmp_path: Path) -> None:
    path = tmp_path / "a" / "b" / "x.safetensors"
    save_file({"a": torch.ones(1)}, path)
    assert path.is_file()
