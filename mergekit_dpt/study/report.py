"""Markdown sections of the reproduction report (``benchmarks/reproduce.py``): tables over folds and
seeds, the sweeps, the investigations and the claims."""

from __future__ import annotations

import statistics
from collections.abc import Mapping, Sequence
from typing import Any

from mergekit_dpt.study.claims import FAILS, HOLDS, PARTLY, Claim
from mergekit_dpt.study.render import markdown_grid, markdown_table
from mergekit_dpt.study.results import METRICS, Row, StudyResult, aggregate

SIX = ("plan ADE", "Col", "FDE", "MR", "pred ADE", "pred FDE")


def average_rows(per_fold: Mapping[str, Sequence[Row]]) -> list[Row]:
    """The mean over folds of each method's per-fold mean (std: over the fold means)."""
    folds = list(per_fold.values())
    out = []
    for row in folds[0]:
        same = [r for rows in folds for r in rows if r.name == row.name]
        keys = list(row.mean)
        mean = {k: statistics.fmean(r.mean[k] for r in same) for k in keys}
        std = {k: statistics.stdev([r.mean[k] for r in same]) for k in keys} if len(same) > 1 else None
        out.append(Row(row.name, row.kind, row.dpt, mean, std, len(same)))
    return out


def fold_rows(runs: Mapping[str, Sequence[StudyResult]], names: Sequence[str]) -> dict[str, list[Row]]:
    return {fold: aggregate(list(rs), names) for fold, rs in runs.items()}


def tables_section(title: str, rows_by_fold: Mapping[str, Sequence[Row]], note: str = "") -> str:
    parts = [f"## {title}", ""]
    if note:
        parts += [note, ""]
    for fold, rows in rows_by_fold.items():
        n = rows[0].n if rows else 0
        parts += [f"### {fold} (mean ± std over {n} seed{'s' if n != 1 else ''})", "", markdown_table(rows), ""]
    if len(rows_by_fold) > 1:
        parts += ["### average over folds (mean ± std of the fold means)", "",
                  markdown_table(average_rows(rows_by_fold)), ""]
    return "\n".join(parts)


def overlap_table(runs: Mapping[str, Sequence[StudyResult]], name: str = "plain") -> str:
    """Overlap(K) (%) per fold, mean ± std over seeds, of the ``plain`` / ``dpt`` / ``dpt_count_zeros`` vectors."""
    first = next(iter(runs.values()))[0].overlap[name]
    ks = [r["k"] for r in first["results"]]
    body = []
    for fold, rs in runs.items():
        cells = []
        for i in range(len(ks)):
            values = [r.overlap[name]["results"][i]["overlap_percent"] for r in rs]
            std = statistics.stdev(values) if len(values) > 1 else 0.0
            cells.append(f"{statistics.fmean(values):.2f} ± {std:.2f}")
        body.append([fold, *cells])
    return markdown_grid(["fold", *[f"K={k:g}%" for k in ks]], body)


def _six(metrics: Mapping[str, Any]) -> list[float]:
    return [float(metrics[m]) for m in METRICS] + [float(metrics["gt_collision_rate"])]


def sweep_table(rows: Sequence[Mapping[str, Any]], label: str) -> str:
    """Setting | shares | the six metrics | GT Col | relative score."""
    header = [label, "shares plan/pred", *SIX, "GT Col", "score"]
    body = []
    for r in rows:
        shares = r.get("shares") or {}
        share = "/".join(f"{shares[t]:.2f}" for t in ("plan", "pred") if t in shares) or "-"
        body.append([_fmt_setting(r["setting"]), share, *_six(r["metrics"]), float(r["score"])])
    return markdown_grid(header, body)


def pretraining_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The pretrained model under each forecaster objective: test metrics, and the validation ADEs."""
    header = ["pretraining", *SIX, "GT Col", "val plan ADE", "val pred ADE"]
    body = []
    for r in rows:
        val = r.get("val")
        extra = [float(val["plan_ade"]), float(val["pred_ade"])] if val else ["-", "-"]
        body.append([r["setting"], *_six(r["metrics"]), *extra])
    return markdown_grid(header, body)


def _fmt_setting(value: Any) -> str:
    return f"{100 * value:g}%" if isinstance(value, float) and value < 1 else str(value)


def k_table(sweep: Mapping[str, Any]) -> str:
    header = ["K (%)", "materials", *SIX, "score"]
    body = []
    for name in ("plain", "dpt"):
        for r in sweep[name]["rows"]:
            body.append([f"{r['setting']:g}", name, *_six(r["metrics"])[:6], float(r["score"])])
    lines = [markdown_grid(header, body), ""]
    for name in ("plain", "dpt"):
        auto = sweep[name]["auto"]
        scores = ", ".join(f"{k}: {v:.4f}" for k, v in auto["scores"].items())
        lines.append(f"- `--k auto` ({name}): picks K = {auto['best']:g}% from validation scores {scores}; "
                     f"test score there {auto['test']['score']:.4f}")
    return "\n".join(lines)


def both_table(both: Mapping[str, Sequence[Mapping[str, Any]]], materials: str) -> str:
    header = ["target", "K (%)", "target ADE single", "target ADE both", "other ADE both", "1/ADE single",
              "1/ADE both"]
    body = []
    for target, rows in both.items():
        other = "pred" if target == "plan" else "plan"
        for r in rows:
            s, b = r["single"][f"{target}_ade"], r["both"][f"{target}_ade"]
            body.append([target, f"{r['k']:g}", s, b, float(r["both"][f"{other}_ade"]), 1 / s, 1 / b])
    return f"{materials} materials, the other task at 40%:\n\n" + markdown_grid(header, body)


def claims_section(claims: Sequence[Claim]) -> str:
    lines = ["| claim | verdict | evidence |", "|---|---|---|"]
    for c in claims:
        lines.append(f"| ({c.key}) {c.statement} | **{c.verdict}** | {c.evidence} |")
    return "\n".join(lines)


def combine(key: str, statement: str, per_fold: Mapping[str, Claim]) -> Claim:
    """One verdict over folds: holds on every fold, partly on some, or on none."""
    verdicts = [c.verdict for c in per_fold.values()]
    if all(v == HOLDS for v in verdicts):
        verdict = HOLDS
    elif any(v in (HOLDS, PARTLY) for v in verdicts):
        verdict = PARTLY
    else:
        verdict = FAILS
    evidence = "<br>".join(f"{fold}: {c.verdict} — {c.evidence}" for fold, c in per_fold.items())
    return Claim(key, statement, verdict, evidence, {f: c.numbers for f, c in per_fold.items()})
