"""Two CPU processes under torchrun (gloo) give the masks and weights of one process on the same global
batches; only rank 0 writes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch

from mergekit_dpt.dpt import distributed as ddp
from mergekit_dpt.dpt import read_log
from mergekit_dpt.io import open_checkpoint
from tests.dpt import _dpt_child as child
from tests.dpt.dpthelpers import bits_equal


def _torchrun(out: Path, cwd: Path, attempts: int = 3) -> None:
    """Launch the 2-process run; a failed launch (rendezvous, sockets on a loaded machine) is retried,
    a finished run is never rerun (its results are compared bit for bit)."""
    env = {**os.environ, "PYTHONPATH": str(Path(child.__file__).parents[2]), "OMP_NUM_THREADS": "1"}
    if sys.platform.startswith("linux"):
        env.setdefault("GLOO_SOCKET_IFNAME", "lo")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           child.__file__, str(out), "--ddp"]
    failures = []
    for _ in range(attempts):
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240, cwd=cwd)
        if proc.returncode == 0:
            return
        failures.append(f"exit {proc.returncode}:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")
    raise AssertionError("torchrun failed every time:\n" + "\n----\n".join(failures))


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
