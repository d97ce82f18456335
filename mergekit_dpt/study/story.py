"""What a study run showed, in one sentence each: specialisation, interference, what DPT changed.

:func:`closing_lines` reads aggregated rows (one run or the mean over seeds) and the encoder cosine
of the plain task vectors, and states each finding with its numbers, whatever they are.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from mergekit_dpt.study.results import METRICS, Row


def gain(before: float, after: float) -> float:
    """Relative improvement in % (positive: ``after`` is lower, i.e. better)."""
    return 100.0 * (1.0 - after / before) if before else 0.0


def specialisation_line(by: Mapping[str, Row]) -> str:
    pre, plan, pred = by["Pretrained (joint)"].mean, by["Plan fine-tune"].mean, by["Pred fine-tune"].mean
    g_plan, g_pred = gain(pre["plan_ade"], plan["plan_ade"]), gain(pre["pred_ade"], pred["pred_ade"])
    low = min(g_plan, g_pred)
    verdict = ("Fine-tuning specialised" if low >= 3.0 else "Fine-tuning specialised only a little (< 3%)"
               if low > 0 else "Fine-tuning did not specialise both tasks")
    return (f"{verdict}: the plan fine-tune's plan ADE is {plan['plan_ade']:.4f} against the pretrained "
            f"model's {pre['plan_ade']:.4f} ({g_plan:+.1f}%), the pred fine-tune's pred ADE "
            f"{pred['pred_ade']:.4f} against {pre['pred_ade']:.4f} ({g_pred:+.1f}%).")


def interference_line(by: Mapping[str, Row], encoder_cosine: float | None) -> str:
    ta, plan, pred = by["Task Arithmetic"].mean, by["Plan fine-tune"].mean, by["Pred fine-tune"].mean
    worse = ta["plan_ade"] > plan["plan_ade"] and ta["pred_ade"] > pred["pred_ade"]
    head = "Plain merging interferes" if worse else "Plain merging does not interfere on both tasks"
    cos = f"; the two task vectors' cosine over the shared encoder is {encoder_cosine:.2f}" \
        if encoder_cosine is not None else ""
    return (f"{head}: Task Arithmetic reaches plan ADE {ta['plan_ade']:.4f} (plan fine-tune "
            f"{plan['plan_ade']:.4f}) and pred ADE {ta['pred_ade']:.4f} (pred fine-tune {pred['pred_ade']:.4f}){cos}.")


def dpt_line(by: Mapping[str, Row]) -> str:
    dsm = by["DPT + SM"].mean
    wins = {name: sum(dsm[m] < by[name].mean[m] for m in METRICS) for name in ("Task Arithmetic", "TIES",
                                                                                "Sparse Merging")}
    sm = by["Sparse Merging"].mean
    beats_all = all(w >= 5 for w in wins.values())
    head = "DPT + SM beats TA, TIES and SM" if beats_all else "DPT + SM does not beat every plain merge"
    counts = ", ".join(f"{n} {w}" for n, w in wins.items())
    return (f"{head} on at least 5 of 6 metrics (metrics better than: {counts}); plan / pred ADE "
            f"{dsm['plan_ade']:.4f} / {dsm['pred_ade']:.4f} against SM's {sm['plan_ade']:.4f} / {sm['pred_ade']:.4f}.")


def closing_lines(rows: Sequence[Row], encoder_cosine: float | None = None) -> list[str]:
    """The three sentences (fewer if a row they need is missing)."""
    by = {r.name: r for r in rows}
    lines = []
    if {"Pretrained (joint)", "Plan fine-tune", "Pred fine-tune"} <= by.keys():
        lines.append(specialisation_line(by))
        if "Task Arithmetic" in by:
            lines.append(interference_line(by, encoder_cosine))
    if {"DPT + SM", "Task Arithmetic", "TIES", "Sparse Merging"} <= by.keys():
        lines.append(dpt_line(by))
    return lines
