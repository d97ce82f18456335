"""Two CPU processes under torchrun (gloo) give the masks and weights of one process on the same global
batches; only rank 0 writes."""

from __future__ import annotations

from pathlib import Path

import torch

from mergekit_dpt.dpt import distributed as ddp
from mergekit_dpt.dpt import read_log
from mergekit_dpt.io import open_checkpoint
from tests.dpt import _dpt_child as child
from tests.dpt.dpthelpers import bits_equal, torchrun


def _torchrun(out: Path, cwd: Path) -> None:
    torchrun(child.__file__, [str(out), "--ddp"], cwd)


def test_two_gloo_processes_equal_one_process(tmp_path: Path) -> None:
    out = tmp_path / "ddp"
    _torchrun(out, tmp_path)
    reference = child.run_reference()
    for task in reference.tasks:
        with open_checkpoint(out / f"{task}.safetensors") as ckpt:
            for name, value in reference.materials[task].items():
                assert bits_equal(ckpt.get_tensor(name), value), (task, name)
        with open_checkpoint(out / f"{task}.mask.safetensors") as ckpt:
            for name, mask in reference.masks[task].items():
                assert torch.equal(ckpt.get_tensor(name), mask), (task, name)
    assert read_log(out / "log.jsonl") == reference.log  # losses are averaged over the ranks
    assert sorted(p.name for p in out.iterdir()) == [  # written once, by rank 0
        ".mergekit_dpt-files.json", "a.mask.safetensors", "a.safetensors", "b.mask.safetensors", "b.safetensors",
        "base.safetensors", "log.jsonl", "run.json",
    ]
    assert [p for p in tmp_path.rglob("*.safetensors") if p.parent != out] == []


def test_single_process_helpers_are_no_ops() -> None:
    assert not ddp.is_distributed() and ddp.rank() == 0 and ddp.world_size() == 1 and ddp.is_main()
    p = torch.nn.Parameter(torch.ones(3))
    p.grad = torch.full((3,), 2.0)
    ddp.average_gradients([p])
    assert p.grad.tolist() == [2.0, 2.0, 2.0]
    assert ddp.mean_over_ranks([torch.tensor(1.5), torch.tensor(2.0)]) == [1.5, 2.0]
    assert ddp.gather_objects({"x": 1}) == [{"x": 1}]
    assert not ddp.init_from_env()  # WORLD_SIZE is not set
