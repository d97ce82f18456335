"""Builders shared by the study tests: metrics, results and analysis reports without any training."""

from __future__ import annotations

from typing import Any

from mergekit_dpt.study.results import MethodResult, StudyResult

# A study of a few batches per stage (tests/study/test_pipeline.py, test_sweeps.py). Its simulator preset and
# learning rates are pinned (not the quick mode's, which follow the preset selection of issue 17): on 10
# validation samples the tests need fine-tunes that beat the pretrained model, so that their deltas are not zero.
MICRO = {"n_samples": 100, "n_test": 0, "pretrain_epochs": 1, "finetune_epochs": 1, "dpt_epochs": 2, "mtl_epochs": 1,
         "jr_epochs": 1, "max_neighbours": 4, "batch_size": 32, "analysis_k": (1.0, 10.0, 50.0),
         "sim": "robot-ttc", "finetune_lr": 3e-4, "dpt_lr": 3e-4}


def metrics(plan: float = 0.5, pred: float = 0.4, col: float = 0.1, **extra: float) -> dict[str, float]:
    """A full MotionMetrics dict; every other metric follows ``plan`` / ``pred``."""
    out = {"plan_ade": plan, "plan_fde": 2 * plan, "collision_rate": col, "gt_collision_rate": 0.3,
           "miss_rate": plan, "pred_ade": pred, "pred_fde": 2 * pred, "n_samples": 100, "n_neighbour_steps": 900}
    return {**out, **extra}


def report(curve: dict[float, float], groups: int = 2) -> dict[str, Any]:
    """An AnalysisReport-shaped dict with the given Overlap(K) per K."""
    results = []
    for k, overlap in curve.items():
        rows = [{"name": f"L{i}", "num_params": 100, "only": {"plan": 10, "pred": 20}, "conflict": 5,
                 "inactive": 65, "union": 35, "overlap_percent": 100 * 5 / 35} for i in range(groups)]
        results.append({"k": k, "overlap_percent": overlap, "groups": rows})
    return {"results": results, "zeros_active": False}


def study(seed: int = 0, shift: float = 0.0, names: dict[str, tuple[float, float]] | None = None) -> StudyResult:
    table = names or {"Constant velocity": (0.6, 0.5), "Plan fine-tune": (0.40, 0.45),
                      "Pred fine-tune": (0.48, 0.35), "DPT plan material": (0.41, 0.45),
                      "DPT pred material": (0.48, 0.36), "Task Arithmetic": (0.46, 0.42), "TIES": (0.45, 0.41),
                      "Sparse Merging": (0.47, 0.40), "DPT + SM": (0.43, 0.38), "DPT + SM + JR": (0.42, 0.37)}
    refs = {"Constant velocity", "Plan fine-tune", "Pred fine-tune", "DPT plan material", "DPT pred material"}
    methods = [MethodResult(n, "reference" if n in refs else "method", n.startswith("DPT"),
                            metrics(p + shift, q + shift)) for n, (p, q) in table.items()]
    overlap = {"plain": report({10.0: 8.0, 50.0: 35.0}), "dpt": report({10.0: 0.0, 50.0: 0.0}),
               "dpt_count_zeros": report({10.0: 0.0, 50.0: 1.0})}
    return StudyResult(config={"mode": "quick", "group_k": [10.0, 50.0]}, data="synthetic", seed=seed, methods=methods,
                       overlap=overlap, dpt={"mask_evolution": []})
