"""A SIGKILLed FSDP2-sharded DPT run (2 processes, gloo) resumes from its sharded state (one file per
rank and a manifest) and ends bit-identical to the same run uninterrupted."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mergekit_dpt.io import open_checkpoint
from tests.dpt import _fsdp_child as child


def _launch(out: Path, state: Path, cwd: Path, kill_at: int | None) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(Path(child.__file__).parents[2]), "OMP_NUM_THREADS": "1"}
    if sys.platform.startswith("linux"):
        env.setdefault("GLOO_SOCKET_IFNAME", "lo")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", child.__file__,
           str(out), "--state", str(state)]
    if kill_at is not None:
        cmd += ["--kill-at", str(kill_at)]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240, cwd=cwd)


@pytest.mark.slow
def test_sigkilled_fsdp_run_resumes_bit_identically(tmp_path: Path) -> None:
    out, state = tmp_path / "out", tmp_path / "state.safetensors"
    killed = _launch(out, state, tmp_path, kill_at=5)  # after step 5; the last state is step 4's
    assert killed.returncode != 0 and not (out / "resumed").exists()
    assert sorted(p.name for p in tmp_path.glob("state*")) == [
        "state.rank0-of-2.step4.safetensors", "state.rank1-of-2.step4.safetensors", "state.safetensors"]
    finished = _launch(out, state, tmp_path, kill_at=None)
    assert finished.returncode == 0, finished.stderr[-4000:]
    assert json.loads((out / "steps.json").read_text()) == [5, 6, 7, 8]  # resumed at step 4, not restarted
    assert sorted(p.name for p in tmp_path.glob("state*")) == [  # older shards removed
        "state.rank0-of-2.step8.safetensors", "state.rank1-of-2.step8.safetensors", "state.safetensors"]
    for name in ("a.safetensors", "a.mask.safetensors", "b.safetensors", "b.mask.safetensors"):
        with open_checkpoint(out / "resumed" / name) as got, open_checkpoint(out / "uninterrupted" / name) as want:
            assert sorted(got.keys()) == sorted(want.keys())
            for key in want.keys():
                a, b = got.get_tensor(key), want.get_tensor(key)
                assert a.dtype == b.dtype and torch.equal(a.view(-1).view(torch.uint8), b.view(-1).view(torch.uint8))
    for name in ("log.jsonl", "run.json"):
        assert (out / "resumed" / name).read_text() == (out / "uninterrupted" / name).read_text()
