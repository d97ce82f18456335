"""The independent stages in worker processes give the same results as one after another."""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors.torch import load_file

from mergekit_dpt.study import Reporter, StudyConfig, Workspace, make_spec, run_study
from mergekit_dpt.study.parallel import default_jobs
from mergekit_dpt.study.stages import pretrain_base
from tests.study.helpers import MICRO


def _ws(root: Path, cache: Path) -> Workspace:
    cfg = StudyConfig.for_mode("quick", **MICRO)
    return Workspace(cfg, make_spec(cfg), root, Reporter(enabled=False), cache_dir=cache)


def test_two_worker_processes_give_the_same_study(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    serial_ws = _ws(tmp_path / "serial", cache)
    base = pretrain_base(serial_ws, tmp_path / "pretrained.safetensors")
    serial = run_study(serial_ws, base)
    parallel_ws = _ws(tmp_path / "parallel", cache)
    parallel = run_study(parallel_ws, base, jobs=2)
    assert [m.name for m in parallel.methods] == [m.name for m in serial.methods]
    assert all(p.metrics == s.metrics for p, s in zip(parallel.methods, serial.methods)), "jobs changed a result"
    assert _no_paths(parallel.overlap) == _no_paths(serial.overlap) and parallel.extras == serial.extras
    assert list(parallel.extras["kept"]) == list(serial.extras["kept"])  # and in the same order
    # the fine-tunes' and DPT's weights are bit for bit those of the serial run
    for name in ("plan.safetensors", "pred.safetensors", "dpt/plan.safetensors", "dpt/pred.safetensors"):
        got, want = load_file(tmp_path / "parallel/seed0" / name), load_file(tmp_path / "serial/seed0" / name)
        assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want), name
    # the workers' stage timings came back, and the pool's own wall time is recorded
    assert any(k.startswith("pcgrad") for k in parallel_ws.reporter.timings)
    assert any("worker processes" in k for k in parallel_ws.reporter.timings)
    assert not any("worker processes" in k for k in serial_ws.reporter.timings)


def _no_paths(overlap: dict[str, dict[str, object]]) -> dict[str, dict[str, object]]:
    """The analysis reports without their input paths (the two runs work in different folders)."""
    return {name: {k: v for k, v in report.items() if k != "inputs"} for name, report in overlap.items()}


def test_default_jobs_is_one_or_two() -> None:
    assert default_jobs() in (1, 2)
