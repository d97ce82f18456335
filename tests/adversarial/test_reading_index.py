"""Hugging Face index files: shards in sub-folders work; escaping paths, missing shards and broken JSON
are one ``Error:`` line; a shard holding unlisted tensors is a warning."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import pytest
import torch

from mergekit_dpt.errors import CheckpointError
from mergekit_dpt.io import open_checkpoint, save_file
from tests.adversarial.contract import assert_no_traceback, cli, sha256_of
from tests.adversarial.hostile import Good, assert_refused_everywhere, good_inputs, model_tensors

INDEX = "model.safetensors.index.json"


@pytest.fixture
def good(tmp_path: Path) -> Good:
    return good_inputs(tmp_path / "good")


def sharded(folder: Path, shard_of: dict[str, str], seed: int = 1, extra: dict[str, str] | None = None) -> Path:
    """A folder whose index maps each tensor of :func:`model_tensors` to ``shard_of[name]`` (a relative
    path); the shards are written there. ``extra``: index entries added without writing anything."""
    tensors = model_tensors(seed)
    by_shard: dict[str, dict[str, torch.Tensor]] = {}
    for name, shard in shard_of.items():
        by_shard.setdefault(shard, {})[name] = tensors[name]
    for shard, part in by_shard.items():
        (folder / shard).parent.mkdir(parents=True, exist_ok=True)
        save_file(part, folder / shard)
    weight_map = {**shard_of, **(extra or {})}
    (folder / INDEX).write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    return folder


SUBFOLDER = {"layers.0.w": "model-00001-of-00002.safetensors", "layers.1.w": "sub/model-00002-of-00002.safetensors",
             "head.b": "sub/model-00002-of-00002.safetensors"}


def test_shard_in_a_subfolder_reads(tmp_path: Path) -> None:
    folder = sharded(tmp_path / "hf", SUBFOLDER)
    with open_checkpoint(folder) as ckpt:
        assert ckpt.keys() == ["head.b", "layers.0.w", "layers.1.w"]
        assert torch.equal(ckpt.get_tensor("layers.1.w"), model_tensors(1)["layers.1.w"])
        assert folder / "sub" / "model-00002-of-00002.safetensors" in ckpt.files


def test_shard_names_are_normalised(tmp_path: Path) -> None:
    spelled = {"layers.0.w": "./sub//a.safetensors", "layers.1.w": "sub/a.safetensors", "head.b": "sub/./a.safetensors"}
    folder = sharded(tmp_path / "hf", {k: "sub/a.safetensors" for k in spelled})
    (folder / INDEX).write_text(json.dumps({"weight_map": spelled}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # one shard, every tensor listed: no warning
        with open_checkpoint(folder) as ckpt:
            assert len(ckpt.files) == 2 and len(ckpt) == 3


def test_shard_in_a_subfolder_through_every_command(tmp_path: Path, good: Good) -> None:
    folder = sharded(tmp_path / "hf", SUBFOLDER)
    before = sha256_of([folder])
    inspected = cli("inspect", folder, "--json")
    assert inspected.exit_code == 0, inspected.stderr
    assert json.loads(inspected.stdout)["num_tensors"] == 3
    analyzed = cli("analyze", "--base", good.base, folder, good.other, "--k", "10", "-q")
    assert analyzed.exit_code == 0, analyzed.stderr
    out = tmp_path / "out.safetensors"
    merged = cli("merge", "--method", "task_arithmetic", "--base", good.base, folder, "-o", out, "-q")
    assert merged.exit_code == 0, merged.stderr
    for outcome in (inspected, analyzed, merged):
        assert_no_traceback(outcome)
    with open_checkpoint(out) as ckpt, open_checkpoint(folder) as ft:
        assert torch.allclose(ckpt.get_tensor("layers.1.w"), ft.get_tensor("layers.1.w"))  # base + (ft - base)
    assert sha256_of([folder]) == before


@pytest.mark.parametrize(
    ("shard", "words"),
    [
        ("../outside.safetensors", ("outside its folder",)),
        ("sub/../../outside.safetensors", ("outside its folder",)),
        ("/etc/outside.safetensors", ("outside its folder",)),
        ("sub\\x.safetensors", ("outside its folder",)),
        ("bad\0name.safetensors", ("outside its folder",)),
        ("missing.safetensors", ("do not exist", "missing.safetensors")),
    ],
    ids=["dotdot", "nested-dotdot", "absolute", "backslash", "nul", "missing"],
)
def test_index_naming_a_bad_shard(tmp_path: Path, good: Good, shard: str, words: tuple[str, ...]) -> None:
    folder = sharded(tmp_path / "hf", {n: "model.part.safetensors" for n in model_tensors(0)})
    (tmp_path / "outside.safetensors").write_bytes((folder / "model.part.safetensors").read_bytes())
    document = json.loads((folder / INDEX).read_text())
    document["weight_map"]["head.b"] = shard
    (folder / INDEX).write_text(json.dumps(document))
    assert_refused_everywhere(folder, good, tmp_path, folder / INDEX, *words)


@pytest.mark.parametrize(
    ("content", "words"),
    [
        (b"{not json", ("cannot read the index", "corrupt")),
        (b"", ("cannot read the index", "corrupt")),
        (b'{"weight_map": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", ("nests more than 64 levels",)),
        (b'{"weight_map": {"a": "x.safetensors", "a": "y.safetensors"}}', ("duplicate key 'a'",)),
        (b'{"weight_map": {"a": 1}}', ("no valid 'weight_map'",)),
        (b'["weight_map"]', ("no valid 'weight_map'",)),
        (b'{"weight_map": {}}', ("lists no tensors",)),
        (b"\xff\xfe{}", ("not UTF-8",)),
    ],
    ids=["not-json", "empty", "deep", "duplicate", "not-strings", "array", "empty-map", "not-utf8"],
)
def test_broken_index(tmp_path: Path, good: Good, content: bytes, words: tuple[str, ...]) -> None:
    folder = tmp_path / "hf"
    folder.mkdir()
    (folder / INDEX).write_bytes(content)
    assert_refused_everywhere(folder, good, tmp_path, folder / INDEX, *words)
    with pytest.raises(CheckpointError, match="index"):
        open_checkpoint(folder / INDEX)  # the index file given directly


def test_shard_lacking_a_listed_tensor(tmp_path: Path, good: Good) -> None:
    folder = sharded(tmp_path / "hf", SUBFOLDER, extra={"ghost.w": "sub/model-00002-of-00002.safetensors"})
    assert_refused_everywhere(folder, good, tmp_path, "sub/model-00002-of-00002.safetensors", "'ghost.w'", INDEX)


def test_shard_holding_unlisted_tensors_is_a_warning(tmp_path: Path, good: Good) -> None:
    folder = sharded(tmp_path / "hf", SUBFOLDER)
    document = json.loads((folder / INDEX).read_text())
    del document["weight_map"]["head.b"]
    (folder / INDEX).write_text(json.dumps(document))
    for args in (["inspect", folder],
                 ["merge", "--method", "task_arithmetic", "--base", good.base, folder, "-o", tmp_path / "o.safetensors",
                  "--allow-missing", "-q"]):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            outcome = cli(*args)
        assert outcome.exit_code == 0, outcome.stderr
        assert "Traceback" not in outcome.stderr
        said = outcome.stderr + "".join(str(w.message) for w in caught)
        assert "not listed" in said and "'head.b'" in said, said


def test_symlinked_shards_of_the_hf_cache_layout_read(tmp_path: Path) -> None:
    """``snapshots/<rev>/shard -> ../../blobs/<sha>``: the index names a path inside the folder; where its
    symlink points is the user's own disk layout (the Hugging Face cache), accepted as before."""
    sharded(tmp_path / "src", SUBFOLDER)
    (tmp_path / "blobs").mkdir()
    snapshot = tmp_path / "snapshots" / "rev"
    (snapshot / "sub").mkdir(parents=True)
    for shard in sorted(set(SUBFOLDER.values())):
        blob = tmp_path / "blobs" / shard.replace("/", "_")
        (tmp_path / "src" / shard).rename(blob)
        (snapshot / shard).symlink_to(blob)
    (tmp_path / "src" / INDEX).rename(snapshot / INDEX)
    with open_checkpoint(snapshot) as ckpt:
        assert torch.equal(ckpt.get_tensor("head.b"), model_tensors(1)["head.b"])
