"""FSDP2-sharded DPT under two CPU processes (torchrun, gloo) gives the masks of one process on the same
global batches, and parameters equal up to floating-point reduction order."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
import torch

from mergekit_dpt.dpt import DPTTrainer, read_log
from mergekit_dpt.dpt.sharding import FSDP, block_policy, parse_sharding, shard_range
from mergekit_dpt.errors import ParameterError
from mergekit_dpt.io import open_checkpoint
from tests.dpt import _fsdp_child as child
from tests.dpt.dpthelpers import TinyNet, bits_equal, loss_a, loss_b, torchrun

# The only allowed difference from one process: the order of floating-point sums. The reduce-scatter
# averages the two ranks' gradients as (g0 + g1) / 2 while autograd accumulates g0 / 2 + g1 / 2 through
# the shared graph, so parameters may differ in the last bits; the selected masks must not.
TOLERANCE = 1e-6


def _torchrun(out: Path, cwd: Path) -> None:
    torchrun(child.__file__, [str(out)], cwd)


def _outside_mask_is_theta0(out: Path) -> None:
    checks = json.loads((out / "theta0_check.json").read_text())
    assert len(checks) == 2 and all(all(rank.values()) for rank in checks), checks


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One torchrun launch: the fp32 run in ``fp32/``, the bf16 mixed-precision run in ``bf16/``, the
    ``allocation="auto"`` run in ``auto/``."""
    root = tmp_path_factory.mktemp("fsdp")
    _torchrun(root / "out", root)
    return root / "out"


def test_fsdp_two_processes_equal_one_process(runs: Path) -> None:
    out = runs / "fp32"
    reference = child.run_reference()
    assert sorted(p.name for p in out.iterdir()) == sorted([  # the files of a single-process run, by rank 0
        ".mergekit_dpt-files.json", "a.mask.safetensors", "a.safetensors", "b.mask.safetensors", "b.safetensors",
        "base.safetensors", "batches.json", "log.jsonl", "run.json", "theta0_check.json",
    ])
    with open_checkpoint(out / "base.safetensors") as ckpt:
        assert all(bits_equal(ckpt.get_tensor(n), v) for n, v in reference.base.items())
    for task in reference.tasks:
        with open_checkpoint(out / f"{task}.mask.safetensors") as ckpt:
            assert sorted(ckpt.keys()) == sorted(reference.mask_file_tensors(task))
            for name, mask in reference.masks[task].items():
                assert torch.equal(ckpt.get_tensor(name), mask), (task, name)  # identical masks
            meta = json.loads(ckpt.metadata()["mergekit_dpt"])  # counts summed over the shards, not gathered
            assert meta["scope_count"] == sum(int(m.sum()) for m in reference.masks[task].values())
            assert meta["count"] == sum(int(m.sum()) for m in reference.mask_file_tensors(task).values())
            assert meta["outside"] == sorted(reference.outside_owned(task))
        with open_checkpoint(out / f"{task}.safetensors") as ckpt:
            assert sorted(ckpt.keys()) == sorted(reference.materials[task])
            for name, value in reference.materials[task].items():
                got = ckpt.get_tensor(name)
                assert got.dtype == value.dtype and got.shape == value.shape
                assert torch.allclose(got, value, rtol=0, atol=TOLERANCE), (task, name)
    _outside_mask_is_theta0(out)
    log = read_log(out / "log.jsonl")
    assert [(r["step"], r["size"], r.get("groups")) for r in log] == \
        [(r["step"], r["size"], r.get("groups")) for r in reference.log]  # group counts summed over shards
    for got, want in zip(log, reference.log):  # losses: means over the ranks, up to reduction order
        assert got["loss"] == pytest.approx(want["loss"], abs=TOLERANCE)
    run = json.loads((out / "run.json").read_text())
    expected = {**reference.record, "world_size": 2}
    assert {k: run[k] for k in expected} == json.loads(json.dumps(expected))


def test_fsdp_bf16_mixed_precision_keeps_fp32_masks_and_theta0(runs: Path) -> None:
    out = runs / "bf16"
    _outside_mask_is_theta0(out)  # the fp32 shards outside M_t are Theta_0 bit for bit
    run = json.loads((out / "run.json").read_text())
    assert run["mask_sizes"] == run["schedule"]["budgets"]
    with open_checkpoint(out / "a.safetensors") as ckpt:
        assert {ckpt.dtype(n) for n in ckpt.keys()} == {torch.float32}  # materials stay fp32


def test_fsdp_auto_allocation_probe_equals_one_process(runs: Path) -> None:
    """Also the batched selection: without forced overlap both tasks' new coordinates of a step are
    one :func:`~mergekit_dpt.select.sharded_batch` (two all-gathers), answered in full once hinted."""
    reference = child.run_reference("auto")
    batches = json.loads((runs / "auto" / "batches.json").read_text())
    assert batches and all(asked == 2 for asked, _ in batches) and [2, 2] in batches, batches
    run = json.loads((runs / "auto" / "run.json").read_text())
    probe, want = run["allocation_probe"], reference.record["allocation_probe"]
    assert probe["shares"] == want["shares"] and probe["batches"] == want["batches"]
    assert probe["coverage"] == pytest.approx(want["coverage"], rel=1e-6)
    for task in reference.tasks:
        with open_checkpoint(runs / "auto" / f"{task}.mask.safetensors") as ckpt:
            for name, mask in reference.masks[task].items():
                assert torch.equal(ckpt.get_tensor(name), mask), (task, name)


def test_fsdp_shared_outside_equals_one_process(runs: Path) -> None:
    """``outside="shared"``: every copy's shards of the shared heads follow the one shared tensor of a
    single process (each task's optimiser in turn); masks identical."""
    reference = child.run_reference(outside="shared")
    out = runs / "shared"
    _outside_mask_is_theta0(out)
    for task in reference.tasks:
        with open_checkpoint(out / f"{task}.mask.safetensors") as ckpt:
            assert sorted(ckpt.keys()) == sorted(reference.mask_file_tensors(task))
            for name, mask in reference.mask_file_tensors(task).items():
                assert torch.equal(ckpt.get_tensor(name), mask), (task, name)
        with open_checkpoint(out / f"{task}.safetensors") as ckpt:
            for name, value in reference.materials[task].items():
                assert torch.allclose(ckpt.get_tensor(name), value, rtol=0, atol=TOLERANCE), (task, name)
    with open_checkpoint(out / "a.safetensors") as a, open_checkpoint(out / "b.safetensors") as b:
        for name in ("head_a.weight", "head_b.bias"):  # one shared value in both materials
            assert bits_equal(a.get_tensor(name), b.get_tensor(name)), name


def test_fsdp_joint_reasoning_equals_one_process(runs: Path) -> None:
    """Joint reasoning sharded: covered coordinates bit-identical to Theta_0, the rest (and the loss
    curve) as in one process on the same global batches, within the reduction-order tolerance."""
    reference = child.run_joint(None)
    want, theta0, masks = reference.state_dict(), child.TinyLM().state_dict(), child.joint_masks()
    losses = json.loads((runs / "joint" / "losses.json").read_text())
    assert losses == pytest.approx(reference.losses, abs=TOLERANCE)
    with open_checkpoint(runs / "joint" / "state.safetensors") as ckpt:
        assert sorted(ckpt.keys()) == sorted(want)
        for name, value in want.items():
            got = ckpt.get_tensor(name)
            assert torch.allclose(got, value, rtol=0, atol=TOLERANCE), name
            if name in masks:
                assert bits_equal(got[masks[name]], theta0[name][masks[name]]), name
    assert not torch.equal(want["head_a.weight"], theta0["head_a.weight"])  # something did train


def test_shard_range_is_fsdp2_dim0_chunking() -> None:
    p = torch.empty(5, 3)  # ceil(5 / 2) = 3 rows on rank 0, 2 on rank 1
    assert [shard_range(p, r, 2) for r in range(2)] == [(0, 9), (9, 6)]
    assert [shard_range(p, r, 4) for r in range(4)] == [(0, 6), (6, 6), (12, 3), (15, 0)]
    assert [shard_range(torch.empty(3), r, 5) for r in range(5)] == [(0, 1), (1, 1), (2, 1), (3, 0), (3, 0)]


def test_default_policy_wraps_the_blocks() -> None:
    assert block_policy(child.TinyLM()) == ["blocks.0", "blocks.1", "blocks.2"]
    assert block_policy(TinyNet()) == ["trunk.0", "trunk.3"]  # parameterless members are skipped


def test_sharding_option_errors() -> None:
    assert parse_sharding("none") is None and parse_sharding("fsdp") == FSDP()
    with pytest.raises(ParameterError, match="'none', 'fsdp'"):
        parse_sharding("zero3")
    tasks = {"a": loss_a, "b": loss_b}
    with pytest.raises(ParameterError, match="torchrun"):  # not under torchrun
        DPTTrainer(TinyNet(), tasks, scope=r"^trunk\.", sharding="fsdp", progress=False)


@pytest.mark.parametrize("outside", ["own", "freeze", "shared"])
def test_fsdp_world_of_one_equals_unsharded(tmp_path: Path, outside: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """In this process, as a world of one rank: the FSDP code path (DTensor shards, sharded selection,
    streamed gathering and writing) gives the unsharded trainer's masks and weights, and the files
    of ``save()`` are byte for byte the unsharded run's (Theta_0 and masks; materials up to the
    tolerance, as the step arithmetic may differ in the last bits)."""
    import torch.distributed as dist

    from tests.dpt.dpthelpers import dataset

    fixed = time.gmtime(1_700_000_000)  # the provenance date: the two runs may be a second apart
    monkeypatch.setattr("mergekit_dpt.provenance.time.gmtime", lambda *args: fixed)
    loader = torch.utils.data.DataLoader(dataset(48, seed=1), batch_size=12)

    def run(sharding: str) -> dict[str, dict[str, torch.Tensor]]:
        trainer = DPTTrainer(TinyNet(), {"a": loss_a, "b": loss_b}, scope=r"^trunk\.", outside=outside,
                             allocation={"a": 0.4, "b": 0.4}, lr=0.01, progress=False, sharding=sharding)
        result = trainer.fit({"a": loader, "b": loader}, epochs=2)
        result.save(tmp_path / sharding)
        return {**{f"{t}.mask": dict(result.masks[t]) for t in result.tasks},
                **{t: dict(m) for t, m in result.materials.items()}}

    reference = run("none")
    dist.init_process_group("gloo", store=dist.FileStore(str(tmp_path / "store"), 1), rank=0, world_size=1)
    try:
        sharded = run("fsdp")
    finally:
        dist.destroy_process_group()
    for key, tensors in reference.items():
        for name, value in tensors.items():
            assert torch.allclose(sharded[key][name].double(), value.double(), rtol=0, atol=TOLERANCE), (key, name)
            if key.endswith(".mask"):
                assert torch.equal(sharded[key][name], value), (key, name)
    for name in ("base.safetensors", "a.mask.safetensors", "b.mask.safetensors", "log.jsonl"):
        assert (tmp_path / "fsdp" / name).read_bytes() == (tmp_path / "none" / name).read_bytes(), name
    for task in ("a", "b"):
        with open_checkpoint(tmp_path / "fsdp" / f"{task}.safetensors") as got, \
                open_checkpoint(tmp_path / "none" / f"{task}.safetensors") as want:
            assert got.keys() == want.keys() and got.metadata() == want.metadata()
            for name in want.keys():
                assert torch.allclose(got.get_tensor(name), want.get_tensor(name), rtol=0, atol=TOLERANCE)


@pytest.mark.parametrize("reshard", [True, False])
def test_last_block_keeps_its_parameters_for_backward(tmp_path: Path, reshard: bool) -> None:
    """After forward, the default frees every block's gathered parameters but the last one's (backward
    needs it first: freeing it would cost one more all-gather a step); ``reshard_after_forward=False``
    keeps them all. Gathered parameters are plain tensors, freed ones DTensor shards again."""
    import torch.distributed as dist
    from torch import nn
    from torch.distributed.tensor import DTensor

    from mergekit_dpt.dpt.sharding import shard_module

    blocks = nn.Sequential(*(nn.Linear(4, 4) for _ in range(3)))
    dist.init_process_group("gloo", store=dist.FileStore(str(tmp_path / "store"), 1), rank=0, world_size=1)
    try:
        shard_module(blocks, FSDP(reshard_after_forward=reshard))
        loss = blocks(torch.ones(2, 4)).sum()
        sharded = [isinstance(block.weight, DTensor) for block in blocks]
        loss.backward()
    finally:
        dist.destroy_process_group()
    assert sharded == ([True, True, False] if reshard else [False, False, False])
