"""The streaming engine on files: memory, dtypes, tied weights, copied tensors, metadata, bad input."""

from __future__ import annotations

import errno
import json
import weakref
from pathlib import Path

import pytest
import torch

from mergekit_dpt.errors import (
    BaseMismatchError,
    KeyMismatchError,
    NonFiniteError,
    OutputError,
    ParameterError,
    ShapeMismatchError,
)
from mergekit_dpt.io import open_checkpoint
from mergekit_dpt.merge import merge, write_merge
from mergekit_dpt.merge.masks import mask_metadata
from mergekit_dpt.provenance import read_provenance
from mergekit_dpt.taskvector import TaskVector
from mergekit_dpt.taskvector.loading import TASK_VECTOR_KIND, base_identity
from mergekit_dpt.taskvector.stores import DictStore
from tests.merge.mergehelpers import checkpoint_set, perturb, random_model, write


class CountingStore(DictStore):
    """A store that counts the tensors it hands out and the distinct buffers it is asked to fill."""

    def __init__(self, tensors: dict[str, torch.Tensor], label: str) -> None:
        super().__init__(tensors, label)
        self.alive: weakref.WeakSet[torch.Tensor] = weakref.WeakSet()
        self.max_alive = 0
        self.buffers: set[int] = set()
        self.capacity = 0

    def get_tensor(self, key: str, out: torch.Tensor | None = None) -> torch.Tensor:
        value = super().get_tensor(key, out)
        if out is None:
            self.alive.add(value)
            self.max_alive = max(self.max_alive, len(self.alive))
        else:
            self.buffers.add(out.data_ptr())
            self.capacity = max(self.capacity, out.numel())
        return value


@pytest.mark.parametrize("method", ["ties", "sparse", "dare_ties"])
def test_memory_does_not_grow_with_the_number_of_tensors(method: str) -> None:
    for layers in (4, 16):
        base = random_model(0, num_layers=layers, width=16)  # the first tensor is the largest
        stores = [CountingStore(base, "base"), CountingStore(perturb(base, 1), "a"),
                  CountingStore(perturb(base, 2), "b")]
        merge(method, stores[0], stores[1:], k=20).to_dict()
        largest = max(v.numel() for v in base.values())
        for store in stores:  # no tensor handed out is kept; a few reused buffers, each one tensor big
            assert store.max_alive == 0 and len(store.buffers) <= 3 and store.capacity == largest


def test_float64_stays_float64_and_bfloat16_computes_in_float32() -> None:
    base = {"w": torch.tensor([1.0, 2.0], dtype=torch.float64) / 3}
    ft = {"w": base["w"] + 1e-12}
    out = merge("task_arithmetic", base, [ft]).to_dict()["w"]
    assert out.dtype == torch.float64 and torch.equal(out, ft["w"])
    b16 = {"w": torch.tensor([1.0, 2.0], dtype=torch.bfloat16)}
    f16 = {"w": torch.tensor([1.5, 2.5], dtype=torch.bfloat16)}
    assert merge("linear", b16, [f16], dtype="float32").to_dict()["w"].tolist() == [1.5, 2.5]
    assert merge("linear", b16, [b16, f16]).to_dict()["w"].dtype == torch.bfloat16


def test_output_dtype_casts_floating_tensors_only() -> None:
    base = {"w": torch.ones(3), "n": torch.tensor(7)}
    out = merge("task_arithmetic", base, [{"w": torch.full((3,), 2.0), "n": torch.tensor(7)}], dtype="bfloat16")
    values = out.to_dict()
    assert values["w"].dtype == torch.bfloat16 and values["n"].dtype == torch.int64


@pytest.mark.parametrize("limit", [0, 100, 10**9])
def test_overlapped_writing_and_reading_give_the_same_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                           limit: int) -> None:
    from mergekit_dpt.merge import engine

    base, plan, pred = checkpoint_set(tmp_path)
    monkeypatch.setattr(engine, "ASYNC_NUMEL", limit)  # none, some or all tensors double-buffered
    write_merge("ties", base, [plan, pred], tmp_path / "out.safetensors", k=30, dtype="bfloat16")
    expected = merge("ties", base, [plan, pred], k=30, dtype="bfloat16").to_dict()
    with open_checkpoint(tmp_path / "out.safetensors") as out:
        assert all(torch.equal(out.get_tensor(k), v) for k, v in expected.items())


def test_tied_weights_are_merged_once(tmp_path: Path) -> None:
    shared = torch.randn(4, 4)
    base = {"embed.weight": shared, "head.weight": shared, "mid.weight": torch.randn(4, 4)}
    torch.save(base, tmp_path / "base.pt")
    for i in (1, 2):
        tied = perturb({"embed.weight": shared, "mid.weight": base["mid.weight"]}, i)
        torch.save({**tied, "head.weight": tied["embed.weight"]}, tmp_path / f"ft{i}.pt")
    result = merge("sparse", tmp_path / "base.pt", [tmp_path / "ft1.pt", tmp_path / "ft2.pt"], k=50)
    summary = result.save(tmp_path / "out.safetensors")
    assert summary.statistics["selections"]["localized"][0]["n"] == 32  # the alias is counted once
    with open_checkpoint(tmp_path / "out.safetensors") as out:
        assert torch.equal(out.get_tensor("embed.weight"), out.get_tensor("head.weight"))
        record = read_provenance(out.metadata())
    assert record is not None and record["copied_from_base"]["alias"] == ["head.weight"]


def test_include_exclude_and_metadata(tmp_path: Path) -> None:
    base, plan, pred = checkpoint_set(tmp_path)
    summary = write_merge("ties", base, [plan, pred], tmp_path / "out.safetensors", k=20, seed=5,
                          exclude=r"norm")
    assert summary.tensors_copied == 3
    with open_checkpoint(tmp_path / "out.safetensors") as out, open_checkpoint(base) as b:
        assert torch.equal(out.get_tensor("layers.0.norm.weight"), b.get_tensor("layers.0.norm.weight"))
        record = read_provenance(out.metadata())
    assert record is not None
    assert record["kind"] == "merge" and record["method"] == "ties" and record["seed"] == 5
    assert record["parameters"]["k"] == [20.0, 20.0] and record["version"]
    assert record["copied_from_base"]["excluded"] == [f"layers.{i}.norm.weight" for i in range(3)]
    first = record["inputs"][0]
    assert first["path"] == str(plan) and first["size"] == plan.stat().st_size and len(first["fingerprint"]) == 64
    assert record["base"]["fingerprint"] != first["fingerprint"]  # the content, not only names and shapes
    assert record["statistics"]["selections"]["trim"][0]["k"] > 0


def test_allow_missing_keeps_the_base_value_and_records_it(tmp_path: Path) -> None:
    base, plan, _ = checkpoint_set(tmp_path)
    partial = perturb(random_model(0), 3)
    del partial["head.weight"]
    short = write(tmp_path / "short.safetensors", partial)
    with pytest.raises(KeyMismatchError, match=r"head\.weight"):
        merge("task_arithmetic", base, [plan, short])
    write_merge("task_arithmetic", base, [plan, short], tmp_path / "out.safetensors", allow_missing=True)
    with open_checkpoint(tmp_path / "out.safetensors") as out, open_checkpoint(base) as b:
        assert torch.equal(out.get_tensor("head.weight"), b.get_tensor("head.weight"))
        record = read_provenance(out.metadata())
    assert record is not None and record["copied_from_base"]["missing"] == ["head.weight"]


def test_shape_mismatch_and_nonfinite_inputs(tmp_path: Path) -> None:
    base, plan, _ = checkpoint_set(tmp_path)
    wrong = {**random_model(0), "head.weight": torch.zeros(5, 16)}
    with pytest.raises(ShapeMismatchError, match=r"head\.weight"):
        merge("ties", base, [plan, write(tmp_path / "wrong.safetensors", wrong)])
    bad = random_model(0)
    bad["layers.1.attn.weight"][0, 0] = float("nan")
    result = merge("ties", base, [plan, write(tmp_path / "nan.safetensors", bad)])
    with pytest.raises(NonFiniteError, match=r"layers\.1\.attn\.weight.*nan\.safetensors"):
        result.save(tmp_path / "out.safetensors")
    assert not (tmp_path / "out.safetensors").exists()


def test_task_vector_files_and_their_base(tmp_path: Path) -> None:
    base, plan, pred = checkpoint_set(tmp_path)
    with open_checkpoint(base) as reader:
        meta = {"mergekit_dpt": json.dumps({"kind": TASK_VECTOR_KIND, "base": base_identity(reader)})}
    for name, ft in (("tau_plan", plan), ("tau_pred", pred)):
        TaskVector.from_checkpoints(base, ft).save(tmp_path / f"{name}.safetensors", meta)
    taus = [tmp_path / "tau_plan.safetensors", tmp_path / "tau_pred.safetensors"]
    from_tv = merge("sparse", base, taus, k=10).to_dict()
    from_ft = merge("sparse", base, [plan, pred], k=10).to_dict()
    assert all(torch.allclose(from_tv[k], from_ft[k], atol=1e-6) for k in from_ft)
    other = write(tmp_path / "other.safetensors", random_model(9))
    with pytest.raises(BaseMismatchError):
        merge("sparse", other, taus, k=10)
    with pytest.raises(ParameterError, match="needs --base"):
        merge("sparse", None, taus, k=10)


def test_masks_restrict_task_vectors(tmp_path: Path) -> None:
    base, plan, pred = checkpoint_set(tmp_path)
    model = random_model(0)
    owned = {k: torch.zeros(v.shape, dtype=torch.bool) for k, v in model.items()}
    owned["layers.0.attn.weight"][:8] = True
    write(tmp_path / "mask.safetensors", {"layers.0.attn.weight": owned["layers.0.attn.weight"]},
          mask_metadata(task="plan"))
    out = merge("task_arithmetic", base, [plan], masks={"plan": tmp_path / "mask.safetensors"}).to_dict()
    with open_checkpoint(base) as b, open_checkpoint(plan) as p:
        expected = b.get_tensor("layers.0.attn.weight").clone()
        expected[:8] = p.get_tensor("layers.0.attn.weight")[:8]
        assert torch.equal(out["layers.0.attn.weight"], expected)
        assert torch.equal(out["head.weight"], b.get_tensor("head.weight"))
    write(tmp_path / "partial.safetensors", {"layers.0.attn.weight": owned["layers.0.attn.weight"]})
    with pytest.raises(KeyMismatchError, match="complete"):
        merge("task_arithmetic", base, [plan], masks={"1": tmp_path / "partial.safetensors"})
    with pytest.raises(ParameterError, match="names task"):
        merge("task_arithmetic", base, [plan], masks={"nobody": tmp_path / "mask.safetensors"})
    sparse = merge("sparse", base, [plan, pred], k=1, masks={"plan": owned}).to_dict()
    plan_delta = (sparse["layers.1.attn.weight"] - model["layers.1.attn.weight"]).abs()
    assert sparse.keys() == model.keys() and plan_delta.sum() >= 0


def test_sparse_restricts_dpt_materials_to_their_mask_files(tmp_path: Path) -> None:
    from mergekit_dpt.provenance import provenance

    model = random_model(0)
    write(tmp_path / "base.safetensors", model)
    owned = {k: torch.zeros(v.shape, dtype=torch.bool) for k, v in model.items()}
    owned["layers.2.attn.weight"][:, :4] = True
    for task, seed in (("plan", 1), ("pred", 2)):
        write(tmp_path / f"{task}.safetensors", perturb(model, seed), provenance("material", task=task))
    write(tmp_path / "plan.mask.safetensors", owned, mask_metadata(task="plan", complete=True))
    files = [tmp_path / "plan.safetensors", tmp_path / "pred.safetensors"]
    with pytest.warns(UserWarning, match="pred.mask.safetensors"):
        auto = merge("sparse", tmp_path / "base.safetensors", files, k=100, weights=[1, 0]).to_dict()
    changed = {k for k in model if not torch.equal(auto[k], model[k])}
    assert changed == {"layers.2.attn.weight"}
    assert torch.equal(auto["layers.2.attn.weight"][:, 4:], model["layers.2.attn.weight"][:, 4:])
    plain = merge("sparse", tmp_path / "base.safetensors", files, k=100, weights=[1, 0], dpt_masks="ignore")
    assert not torch.equal(plain["head.weight"], model["head.weight"])


def test_outputs_are_bit_identical_with_a_fixed_date(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    base, plan, pred = checkpoint_set(tmp_path)
    for name in ("a", "b"):
        write_merge("dare_ties", base, [plan, pred], tmp_path / f"{name}.safetensors", seed=1, p=0.3)
    assert (tmp_path / "a.safetensors").read_bytes() == (tmp_path / "b.safetensors").read_bytes()


def test_never_overwrites_an_input_and_fails_before_reading(tmp_path: Path) -> None:
    base, plan, pred = checkpoint_set(tmp_path)
    before = plan.read_bytes()
    with pytest.raises(OutputError, match="overwrite the input"):
        write_merge("sparse", base, [plan, pred], plan, k=1)
    assert plan.read_bytes() == before


def test_a_failed_write_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    base, plan, pred = checkpoint_set(tmp_path)
    from mergekit_dpt.io import shardfile as writer  # the shard file does the writes

    calls = {"n": 0}
    real = writer.write_all

    def full_disk(fd: int, data: memoryview, offset: int) -> None:
        calls["n"] += 1
        if calls["n"] > 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(fd, data, offset)

    monkeypatch.setattr(writer, "write_all", full_disk)
    with pytest.raises(OutputError, match="No space left"):
        write_merge("ties", base, [plan, pred], tmp_path / "out.safetensors")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["base.safetensors", "plan.safetensors", "pred.safetensors"]


def test_hf_folder_in_hf_folder_out(tmp_path: Path) -> None:
    model = random_model(0)
    folders = []
    for name, tensors in (("base", model), ("plan", perturb(model, 1)), ("pred", perturb(model, 2))):
        folder = tmp_path / name
        folder.mkdir()
        write(folder / "model.safetensors", tensors, {"format": "pt"})
        (folder / "config.json").write_text('{"model_type": "toy"}')
        folders.append(folder)
    summary = write_merge("ties", folders[0], folders[1:], tmp_path / "merged", max_shard_size="1KB")
    names = sorted(p.name for p in (tmp_path / "merged").iterdir())
    assert "config.json" in names and "model.safetensors.index.json" in names and len(summary.output) > 3
    with open_checkpoint(tmp_path / "merged") as out:
        assert out.format == "safetensors-sharded" and set(out.keys()) == set(model)


def test_unknown_method_and_parameters_fail_before_any_file_is_opened(tmp_path: Path) -> None:
    missing = tmp_path / "does-not-exist.safetensors"
    with pytest.raises(ParameterError, match="known methods"):
        merge("tie", missing, [missing])
    with pytest.raises(ParameterError, match="no parameter 'density'"):
        merge("ties", missing, [missing], density=0.2)
    with pytest.raises(ParameterError, match=r"outside \(0, 100\]"):
        merge("sparse", missing, [missing], k=0)
    with pytest.raises(ParameterError, match="weights"):
        merge("ties", missing, [missing, missing], weights="1")


def test_a_merge_result_closes_its_files(tmp_path: Path) -> None:
    import os

    from tests.merge.mergehelpers import checkpoint_set

    base, plan, pred = checkpoint_set(tmp_path)
    before = len(os.listdir("/proc/self/fd"))
    results = [merge("task_arithmetic", base, [plan, pred]) for _ in range(5)]
    assert len(os.listdir("/proc/self/fd")) > before  # each result holds its three files open
    for result in results:
        with result:
            result["head.weight"]
    assert len(os.listdir("/proc/self/fd")) == before
    results[0].close()  # twice is fine
