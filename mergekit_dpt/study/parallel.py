"""The study's independent training stages, one after another or in worker processes side by side.

After pretraining, the plain plan and pred fine-tunes, DPT and PCGrad / CAGrad all start from the
pretrained model and need nothing from each other. On a machine with two cores (and one torch thread
per process, the fastest setting for these small models) ``jobs=2`` runs them in two worker processes.
Every stage seeds itself (``torch.manual_seed`` at the start of each training loop; shuffling and
rotations drawn from (seed, epoch)), so a stage gives the same weights in a worker as in the main
process: ``jobs`` changes the wall time, never a result (tests/study/test_parallel.py checks this).
Workers read the splits from the workspace's cache folder, print their summary lines without bars,
and send back their results, stage timings and notes.
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torch import nn

from mergekit_dpt.motion.dpt_stage import DPTSummary
from mergekit_dpt.study.stages import Workspace, finetune_task, joint_train, run_dpt

MTL = ("pcgrad", "cagrad")
LONGEST_FIRST = ("dpt", "plan", "pred", *MTL)  # submission order: the longest stages first (measured)
SERIAL_ORDER = ("plan", "pred", "dpt", *MTL)


@dataclass
class Trained:
    """What the independent stages made: the fine-tunes' files, DPT's summary, the PCGrad / CAGrad models."""

    plan: Path
    pred: Path
    dpt: DPTSummary
    joint: dict[str, nn.Module] = field(default_factory=dict)  # empty: train them later, in order


def default_jobs() -> int:
    """Two worker processes where the machine has two cores or more, else one."""
    return min(2, os.cpu_count() or 1)


def train_independent(ws: Workspace, base: Path, *, jobs: int = 1, baselines: bool = True) -> Trained:
    """The fine-tunes and DPT (and, with ``jobs`` > 1 and ``baselines``, PCGrad / CAGrad) from ``base``.

    ``jobs`` = 1, or a workspace without a cache folder (workers could not share the splits): in this
    process, in the order fine-tune plan, fine-tune pred, DPT.
    """
    seed_dir = ws.work / f"seed{ws.cfg.seed}"
    if jobs > 1 and ws.cache_dir is None:
        ws.reporter.line(f"jobs = {jobs} needs the workspace's cache folder (the workers read the splits from "
                         "it); none is set, so the stages run one after another")
    if jobs <= 1 or ws.cache_dir is None:
        plan = finetune_task(ws, base, "plan", seed_dir / "plan.safetensors")
        pred = finetune_task(ws, base, "pred", seed_dir / "pred.safetensors")
        return Trained(plan, pred, run_dpt(ws, base, seed_dir / "dpt"))
    ws.splits()  # written to the cache folder before any worker reads it
    names = [n for n in LONGEST_FIRST if baselines or n not in MTL]
    out: dict[str, Any] = {}
    with ws.reporter.stage(f"{', '.join(names)} in {jobs} worker processes", bar=False) as stage:
        import multiprocessing

        args = (ws.cfg.to_dict(), ws.spec.to_dict(), str(ws.work), str(ws.cache_dir), ws.device, str(base),
                ws.reporter.enabled, _threads())
        with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {name: pool.submit(_worker, name, *args) for name in names}
            done = {name: future.result() for name, future in futures.items()}
        for name in SERIAL_ORDER:  # timings and notes in the order of a serial run
            if name in done:
                out[name], timings, notes = done[name]
                for stage_name, seconds in timings.items():
                    ws.reporter.timings[stage_name] = ws.reporter.timings.get(stage_name, 0.0) + seconds
                ws.notes.update(notes)
        stage.summary = "; ".join(f"{n} {_stage_seconds(ws, n):.1f} s" for n in names)
    joint = {name: _module(ws, base, out[name]) for name in MTL if name in out}
    return Trained(Path(out["plan"]), Path(out["pred"]), out["dpt"], joint)


def _stage_seconds(ws: Workspace, job: str) -> float:
    """The recorded seconds of a job's stage (its name starts as in :mod:`.stages`)."""
    prefix = {"plan": "fine-tune plan", "pred": "fine-tune pred", "dpt": "DPT ", "pcgrad": "pcgrad",
              "cagrad": "cagrad"}[job]
    return sum(s for name, s in ws.reporter.timings.items() if name.startswith(prefix))


def _threads() -> int:
    import torch

    return int(torch.get_num_threads())


def _module(ws: Workspace, base: Path, state: dict[str, Any]) -> nn.Module:
    from mergekit_dpt.motion.checkpoint import load_model

    model = load_model(base, ws.device)
    model.load_state_dict(state)
    return model.eval()


def _run_job(ws: Workspace, base: Path, job: str) -> Any:
    seed_dir = ws.work / f"seed{ws.cfg.seed}"
    if job in ("plan", "pred"):
        return str(finetune_task(ws, base, job, seed_dir / f"{job}.safetensors"))
    if job == "dpt":
        return run_dpt(ws, base, seed_dir / "dpt")
    model = joint_train(ws, base, job)
    return {k: v.detach().cpu() for k, v in model.state_dict().items()}


def _worker(job: str, cfg: dict[str, Any], spec: dict[str, Any], work: str, cache_dir: str, device: str,
            base: str, progress: bool, threads: int) -> tuple[Any, dict[str, float], dict[str, str]]:
    """One stage in a worker process: (its result, its stage timings, its notes)."""
    import torch

    from mergekit_dpt.motion.data.spec import DataSpec
    from mergekit_dpt.study.config import StudyConfig
    from mergekit_dpt.study.progress import Reporter

    torch.set_num_threads(threads)
    ws = Workspace(StudyConfig.from_dict(cfg), DataSpec.from_dict(spec), Path(work),
                   Reporter(enabled=progress, bars=False), device=device, cache_dir=Path(cache_dir))
    value = _run_job(ws, Path(base), job)
    return value, dict(ws.reporter.timings), dict(ws.notes)
