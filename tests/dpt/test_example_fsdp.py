"""examples/dpt_fsdp.py at small size under torchrun (2 processes): FSDP2 DPT -> analyze -> merge."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "dpt_fsdp.py"


@pytest.mark.slow
def test_example_fsdp_small(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    if sys.platform.startswith("linux"):
        env.setdefault("GLOO_SOCKET_IFNAME", "lo")
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(EXAMPLE),
           "--out", str(out), "--small"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "next-token accuracy" in proc.stdout
    report = json.loads((out / "report.json").read_text())
    assert [r["overlap_percent"] for r in report["overlap"]["results"]] == [0.0, 0.0, 0.0]  # disjoint masks
    acc = report["accuracy"]
    for task in ("up", "skip"):
        assert acc[task][task] > acc["base"][task] + 0.03  # each material learnt its task
        assert acc["merged"][task] > acc["base"][task] + 0.02  # the merge keeps both
    run = json.loads((out / "run.json").read_text())
    assert run["world_size"] == 2 and run["mask_sizes"] == run["schedule"]["budgets"]
    assert (out / "merged.safetensors").exists()
