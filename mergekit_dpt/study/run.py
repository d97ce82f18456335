"""One run of the paper's pipeline on one data set and seed: :func:`run_study`.

joint game-theoretic pretraining -> plain plan and pred fine-tunes -> DPT materials -> merges (Task
Arithmetic, TIES, Sparse Merging, each without and with DPT; Localize-and-Stitch and T-Switch without)
-> DPT + SM + Joint Reasoning -> the Ensemble baseline -> PCGrad and CAGrad joint training -> the
test-split metrics of everything, and the skill-conflict analysis of the plain and the DPT materials.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from torch import nn

from mergekit_dpt.motion.metrics import constant_velocity, evaluate
from mergekit_dpt.study.ensemble import Ensemble
from mergekit_dpt.study.merging import (
    DPT_NAMES,
    Evaluator,
    Materials,
    changed_coordinates,
    encoder_cosine,
    merge_settings,
    merged,
)
from mergekit_dpt.study.parallel import Trained, train_independent
from mergekit_dpt.study.results import MethodResult, StudyResult, machine_info
from mergekit_dpt.study.stages import Workspace, joint_reason, joint_train, pretrain_base

ORDER = (
    "Constant velocity", "Pretrained (joint)", "Plan fine-tune", "Pred fine-tune", "DPT plan material",
    "DPT pred material", "Ensemble", "Task Arithmetic", "TIES", "Localize-and-Stitch", "T-Switch",
    "Sparse Merging", "PCGrad", "CAGrad", "DPT + TA", "DPT + TIES", "DPT + SM", "DPT + SM + JR",
)
TABLE1 = ("Constant velocity", "Pretrained (joint)", "Ensemble", "Task Arithmetic", "TIES", "Localize-and-Stitch",
          "T-Switch", "Sparse Merging", "PCGrad", "CAGrad", "DPT + SM", "DPT + SM + JR", "Plan fine-tune",
          "Pred fine-tune")
TABLE2 = ("Plan fine-tune", "DPT plan material", "Pred fine-tune", "DPT pred material", "Task Arithmetic",
          "DPT + TA", "TIES", "DPT + TIES", "Sparse Merging", "DPT + SM")


def run_study(ws: Workspace, base: Path | None = None, *, baselines: bool = True, jobs: int = 1) -> StudyResult:
    """The whole pipeline for ``ws.cfg`` (``base``: a shared pretrained model, else pretrained here).

    ``baselines=False`` skips Joint Reasoning and PCGrad / CAGrad (the capacity study needs Table 2 only).
    ``jobs`` > 1: the stages that only need the pretrained model run in that many worker processes
    (:mod:`.parallel`; the same results, less wall time on several cores).
    """
    start = time.perf_counter()
    cfg = ws.cfg
    base = base or pretrain_base(ws, ws.work / "pretrained.safetensors")
    seed_dir = ws.work / f"seed{cfg.seed}"
    trained = train_independent(ws, base, jobs=jobs, baselines=baselines)
    plain, summary = Materials(base, trained.plan, trained.pred, False), trained.dpt
    dpt = Materials.from_dpt(seed_dir / "dpt")
    ev = Evaluator(base, lambda m: _metrics(ws, m), ws.device)
    methods = reference_rows(ws, ev, plain, dpt)
    rows, sm_state = merge_rows(ws, ev, plain, dpt)
    methods += rows
    if baselines:
        methods += joint_rows(ws, ev, base, sm_state, trained)
    overlap = analysis_stage(ws, plain, dpt)
    rank = {n: i for i, n in enumerate(ORDER)}
    methods.sort(key=lambda m: rank.get(m.name, len(rank)))
    dpt_record = {**summary.to_dict(), "mask_evolution": mask_evolution(seed_dir / "dpt" / "log.jsonl")}
    extras = {"encoder_cosine": {"plain": encoder_cosine(plain), "dpt": encoder_cosine(dpt)},
              "kept": dict(ws.notes)}
    return StudyResult(config=cfg.to_dict(), data=ws.spec.describe(), seed=cfg.seed, methods=methods, overlap=overlap,
                       dpt=dpt_record, timings=dict(ws.reporter.timings),
                       wall_seconds=time.perf_counter() - start, machine=machine_info(), extras=extras)


def joint_rows(ws: Workspace, ev: Evaluator, base: Path, sm_state: Any, trained: Trained) -> list[MethodResult]:
    """DPT + SM + JR (only the coordinates the sparse merge left alone train), PCGrad and CAGrad (trained
    here unless the worker processes already did)."""
    cfg = ws.cfg
    masks = changed_coordinates(ev.base_state, sm_state)
    jr = joint_reason(ws, ev.model(sm_state), masks)
    kept = int(sum(int(m.sum()) for m in masks.values()))
    rows = [MethodResult("DPT + SM + JR", "method", True, _metrics(ws, jr),
                         {"epochs": cfg.jr_epochs, "lr": cfg.jr_lr, "kept": kept})]
    for name, method in (("PCGrad", "pcgrad"), ("CAGrad", "cagrad")):
        model = trained.joint[method] if method in trained.joint else joint_train(ws, base, method)
        rows.append(MethodResult(name, "method", False, _metrics(ws, model),
                                 {"epochs": cfg.mtl_epochs, "lr": cfg.finetune_lr}))
    return rows


def mask_evolution(log_path: Path, points: int = 60) -> list[dict[str, Any]]:
    """The growth-phase records of a DPT log (step and per-group mask counts), at most ``points`` of them."""
    from mergekit_dpt.dpt import read_log

    growth = [{"step": r["step"], "phase": r["phase"], "groups": r["groups"]}
              for r in read_log(log_path) if r.get("phase") == "growth" and "groups" in r]
    if len(growth) <= points:
        return growth
    every = -(-len(growth) // points)
    return [r for i, r in enumerate(growth) if i % every == 0 or i == len(growth) - 1]


def _metrics(ws: Workspace, model: nn.Module) -> dict[str, float]:
    return ws.evaluate(model).to_dict()


def reference_rows(ws: Workspace, ev: Evaluator, plain: Materials, dpt: Materials) -> list[MethodResult]:
    """Constant velocity, the pretrained model, the single-task models (plain and DPT), the Ensemble."""
    from mergekit_dpt.motion.checkpoint import load_model

    with ws.reporter.stage("evaluate single models", bar=False) as stage:
        rows = [MethodResult("Constant velocity", "reference", False,
                             evaluate(constant_velocity, ws.loader("test")).to_dict())]
        models = {"Pretrained (joint)": (plain.base, False), "Plan fine-tune": (plain.plan, False),
                  "Pred fine-tune": (plain.pred, False), "DPT plan material": (dpt.plan, True),
                  "DPT pred material": (dpt.pred, True)}
        for name, (path, is_dpt) in models.items():
            rows.append(MethodResult(name, "reference", is_dpt, _metrics(ws, load_model(path, ws.device))))
        ensemble = Ensemble([load_model(plain.plan, ws.device), load_model(plain.pred, ws.device)])
        rows.append(MethodResult("Ensemble", "method", False, _metrics(ws, ensemble), {"members": ["plan", "pred"]}))
        n = int(rows[0].metrics["n_samples"])
        stage.summary = f"{len(rows)} models on {n:,} test samples; GT plan collides in " \
                        f"{100 * rows[0].metrics['gt_collision_rate']:.1f}%"
    return rows


def merge_rows(ws: Workspace, ev: Evaluator, plain: Materials, dpt: Materials) -> tuple[list[MethodResult], Any]:
    """Every merge of the study (and the DPT + SM state, for Joint Reasoning)."""
    rows: list[MethodResult] = []
    sm_state: Any = None
    settings = merge_settings(ws.cfg)
    with ws.reporter.stage("merge and evaluate", total=len(settings) + len(DPT_NAMES)) as stage:
        for name, (method, params) in settings.items():
            rows.append(MethodResult(name, "method", False, ev(merged(method, plain, **params)),
                                     {"method": method, **params}))
            stage.advance(info=name)
            if name in DPT_NAMES:
                state = merged(method, dpt, **params)
                rows.append(MethodResult(DPT_NAMES[name], "method", True, ev(state), {"method": method, **params}))
                sm_state = state if method == "sparse" else sm_state
                stage.advance(info=DPT_NAMES[name])
        by = {r.name: r for r in rows}
        sm, dsm = by["Sparse Merging"], by["DPT + SM"]
        stage.summary = (f"SM plan/pred ADE {sm.metrics['plan_ade']:.4f}/{sm.metrics['pred_ade']:.4f}; DPT + SM "
                         f"{dsm.metrics['plan_ade']:.4f}/{dsm.metrics['pred_ade']:.4f}")
    return rows, sm_state


def analysis_stage(ws: Workspace, plain: Materials, dpt: Materials) -> dict[str, dict[str, Any]]:
    """Overlap(K) and layer-group counts of the plain and of the DPT task vectors (whole model)."""
    from mergekit_dpt.analysis import analyze

    ks = list(ws.cfg.analysis_k)
    with ws.reporter.stage("skill-conflict analysis", bar=False) as stage:
        reports = {
            "plain": analyze(plain.base, [plain.plan, plain.pred], names=["plan", "pred"], k=ks),
            "dpt": analyze(dpt.base, [dpt.plan, dpt.pred], names=["plan", "pred"], k=ks),
            "dpt_count_zeros": analyze(dpt.base, [dpt.plan, dpt.pred], names=["plan", "pred"], k=ks,
                                       count_zeros=True),
        }
        lo, hi = ks[0], ks[-1]
        stage.summary = ", ".join(
            f"{name} Overlap({lo:g}%) {r.result(lo).overlap_percent:.2f}%, ({hi:g}%) "
            f"{r.result(hi).overlap_percent:.2f}%" for name, r in reports.items() if name != "dpt_count_zeros")
    return {name: r.to_json() for name, r in reports.items()}
