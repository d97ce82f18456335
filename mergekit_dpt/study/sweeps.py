"""The paper's sensitivity studies on one data set and seed, and the two adaptive choices of §4.

* :func:`dpt_sweep` — DPT + Sparse Merging (at ``cfg.sm_k`` and any other K) for several allocation
  ratios (90:10 ... 10:90 and ``auto``), growth:frozen schedules, forced-overlap levels or learning rates;
* :func:`k_sweep` — Sparse Merging of the plain and the DPT materials for K in 1..40%, and ``--k auto``
  (:func:`mergekit_dpt.merge.auto.choose_k` scored on the validation split);
* :func:`both_merged` — "Both Merged" (target at K, the other task at 40%) against the single-task
  merge of the target at K, for K = 10..90%.

Every row holds the test-split metrics and the relative score ``plan ADE / base plan ADE + pred ADE /
base pred ADE`` (2 = as good as the pretrained model; lower is better) used to rank settings.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mergekit_dpt.motion.checkpoint import load_model
from mergekit_dpt.motion.metrics import MotionMetrics
from mergekit_dpt.motion.scoring import relative_score
from mergekit_dpt.study.merging import Evaluator, Materials, merged
from mergekit_dpt.study.stages import Workspace, run_dpt

ALLOCATIONS = ("90:10", "75:25", "50:50", "25:75", "10:90", "auto")
GROWTHS = ("1:3", "1:1", "3:1")
OVERLAPS = (0.0, 0.05, 0.10, 0.20, 0.30)
K_SWEEP = (1.0, 2.0, 5.0, 10.0, 20.0, 40.0)
BOTH_K = (10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0)
SETTINGS = {"allocation": ALLOCATIONS, "growth": GROWTHS, "forced_overlap": OVERLAPS}


def row(label: Any, metrics: MotionMetrics | dict[str, Any], reference: MotionMetrics, **extra: Any) -> dict[str, Any]:
    m = metrics if isinstance(metrics, MotionMetrics) else MotionMetrics(**metrics)
    return {"setting": label, "metrics": m.to_dict(), "score": relative_score(m, reference), **extra}


def _folder(ws: Workspace, name: str, value: Any) -> Path:
    cfg = ws.cfg
    if value == getattr(cfg, name):
        return ws.work / f"seed{cfg.seed}" / "dpt"  # the main study's run: reused, not retrained
    text = str(value).replace(":", "-")
    return ws.work / f"seed{cfg.seed}" / f"dpt-{name}-{text}"


def dpt_sweep(ws: Workspace, base: Path, name: str, values: Sequence[Any] | None = None,
              ks: Sequence[float] | None = None) -> list[dict[str, Any]]:
    """DPT + SM at each K of ``ks`` (default: ``cfg.sm_k``) for each value of ``name`` (allocation, growth,
    forced_overlap or dpt_lr); every row records its ``k``. The DPT run of a value is trained once."""
    ev = Evaluator(base, ws.evaluate, ws.device)
    reference = ev(ev.base_state)
    out = []
    for value in values or SETTINGS[name]:
        folder = _folder(ws, name, value)
        summary = run_dpt(ws, base, folder, **{name: value})
        materials = Materials.from_dpt(folder)
        single = {t: ws.evaluate(load_model(materials.task(t), ws.device)).to_dict() for t in ("plan", "pred")}
        for k in ks or (ws.cfg.sm_k,):
            metrics = ev(merged("sparse", materials, k=k))
            out.append(row(value, metrics, reference, k=k, shares=summary.shares, probe=summary.probe,
                           materials=single))
    return out


def at_k(rows: Sequence[dict[str, Any]], k: float, default_k: float) -> list[dict[str, Any]]:
    """The rows of a :func:`dpt_sweep` made at ``k`` (rows without a ``k`` were made at ``default_k``)."""
    return [r for r in rows if float(r.get("k", default_k)) == float(k)]


def k_sweep(ws: Workspace, plain: Materials, dpt: Materials, ks: Sequence[float] = K_SWEEP) -> dict[str, Any]:
    """Sparse Merging at each K (plain and DPT), and the K that ``choose_k`` picks on validation."""
    from mergekit_dpt.merge.auto import choose_k
    from mergekit_dpt.motion.scoring import model_scorer

    ev = Evaluator(plain.base, ws.evaluate, ws.device)
    reference = ev(ev.base_state)
    out: dict[str, Any] = {}
    for name, materials in (("plain", plain), ("dpt", dpt)):
        rows = [row(k, ev(merged("sparse", materials, k=k)), reference) for k in ks]
        score = model_scorer(materials.base, ws.spec, split="val", cache_dir=ws.cache_dir)
        auto = choose_k("sparse", str(materials.base), [str(materials.plan), str(materials.pred)], score, list(ks))
        picked = next(r for r in rows if r["setting"] == auto.best)
        out[name] = {"rows": rows, "auto": {**auto.to_json(), "test": picked}}
    return out


def both_merged(ws: Workspace, materials: Materials, ks: Sequence[float] = BOTH_K, other: float = 40.0
                ) -> dict[str, list[dict[str, Any]]]:
    """Per target task: the single-task merge at K and the two-task merge (target K, other ``other``)."""
    ev = Evaluator(materials.base, ws.evaluate, ws.device)
    reference = ev(ev.base_state)
    out: dict[str, list[dict[str, Any]]] = {}
    for target, rest in (("plan", "pred"), ("pred", "plan")):
        rows = []
        for k in ks:
            single = ev(merged("sparse", materials, (target,), k=k))
            both = ev(merged("sparse", materials, (target, rest), k=(k, other)))
            rows.append({"k": k, "single": single.to_dict(), "both": both.to_dict(),
                         "score_single": relative_score(single, reference),
                         "score_both": relative_score(both, reference)})
        out[target] = rows
    return out
