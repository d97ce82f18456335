"""FSDP2-sharded DPT under two CPU processes (torchrun, gloo) gives the masks of one process on the same
global batches, and parameters equal up to floating-point reduction order."""

from __future__ import annotations

import json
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
        "base.safetensors", "log.jsonl", "run.json", "theta0_check.json",
    ])
    with open_checkpoint(out / "base.safetensors") as ckpt:
        assert all(bits_equal(ckpt.get_tensor(n), v) for n, v in reference.base.items())
    for task in reference.tasks:
        with open_checkpoint(out / f"{task}.mask.safetensors") as ckpt:
            assert sorted(ckpt.keys()) == sorted(reference.mask_file_tensors(task))
            for name, mask in reference.masks[task].items():
                assert torch.equal(ckpt.get_tensor(name), mask), (task, name)  # identical masks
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
    reference = child.run_reference("auto")
    run = json.loads((runs / "auto" / "run.json").read_text())
    probe, want = run["allocation_probe"], reference.record["allocation_probe"]
    assert probe["shares"] == want["shares"] and probe["batches"] == want["batches"]
    assert probe["coverage"] == pytest.approx(want["coverage"], rel=1e-6)
    for task in reference.tasks:
        with open_checkpoint(runs / "auto" / f"{task}.mask.safetensors") as ckpt:
            for name, mask in reference.masks[task].items():
                assert torch.equal(ckpt.get_tensor(name), mask), (task, name)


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
    with pytest.raises(ParameterError, match="outside='shared'"):
        DPTTrainer(TinyNet(), tasks, scope=r"^trunk\.", outside="shared", sharding="fsdp", progress=False)


@pytest.mark.parametrize("outside", ["own", "freeze"])
def test_fsdp_world_of_one_equals_unsharded(tmp_path: Path, outside: str) -> None:
    """In this process, as a world of one rank: the FSDP code path (DTensor shards, sharded selection,
    gathering) gives the unsharded trainer's masks and weights."""
    import torch.distributed as dist

    from tests.dpt.dpthelpers import dataset

    loader = torch.utils.data.DataLoader(dataset(48, seed=1), batch_size=12)

    def run(sharding: str) -> dict[str, dict[str, torch.Tensor]]:
        trainer = DPTTrainer(TinyNet(), {"a": loss_a, "b": loss_b}, scope=r"^trunk\.", outside=outside,
                             allocation={"a": 0.4, "b": 0.4}, lr=0.01, progress=False, sharding=sharding)
        result = trainer.fit({"a": loader, "b": loader}, epochs=2)
        return {**{f"{t}.mask": result.masks[t] for t in result.tasks}, **result.materials}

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
