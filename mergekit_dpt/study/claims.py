"""The paper's claims (issue 6, §3 and §4) checked against the study's numbers.

Each check returns a :class:`Claim` with a verdict (``holds``, ``partly``, ``does not hold``) and the
numbers behind it. The rules are fixed here, before looking at any result, and are deliberately plain:

* (a) plain Overlap(K) rises with K: non-decreasing over the analysed K and higher at the largest K
  than at the smallest (the paper: 8.35% at K = 10 to 39.25% at K = 50);
* (b) DPT materials have zero overlap at every K (zeros of a task vector never active) *and* each
  material's own-task ADE is within 5% of the plain fine-tune's (``partly`` if only the first);
* (c) DPT + SM has a lower mean than each of TA, TIES and SM (no DPT) on >= 5 of the 6 metrics
  (``partly``: against some of them);
* (d) DPT + SM + JR is better than DPT + SM on >= 5 of 6 metrics (``partly``: 3 or 4);
* (e) more forced overlap degrades DPT + SM: plan and pred ADE non-decreasing over the levels
  (``partly``: both rise from 0% to 30% but not monotonically);
* (f) a small share costs its task less than "Both Merged" saturation suggests: with a 10% share
  (plan 10:90, pred 90:10), the task's ADE after DPT + SM is no worse than the best ADE that task
  reaches in the plain "Both Merged" sweep (``partly``: at a 25% share only);
* auto K / auto allocation match (test score within 0.1% of) or beat the best hand-picked setting
  (``partly``: no better than the best but at least as good as the default, K = 1% / 50:50).
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from mergekit_dpt.study.results import METRICS, Row

HOLDS, PARTLY, FAILS = "holds", "partly", "does not hold"


@dataclass(frozen=True)
class Claim:
    key: str
    statement: str
    verdict: str
    evidence: str
    numbers: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def mean_curve(reports: Sequence[Mapping[str, Any]]) -> list[tuple[float, float]]:
    """Overlap(K) averaged over runs (reports: AnalysisReport JSON with the same K list)."""
    ks = [r["k"] for r in reports[0]["results"]]
    return [(k, sum(rep["results"][i]["overlap_percent"] for rep in reports) / len(reports)) for i, k in enumerate(ks)]


def claim_a(reports: Sequence[Mapping[str, Any]]) -> Claim:
    curve = mean_curve(reports)
    values = [v for _, v in curve]
    rising = all(b >= a for a, b in itertools.pairwise(values)) and values[-1] > values[0]
    at = dict(curve)
    text = ", ".join(f"K={k:g}%: {v:.2f}%" for k, v in curve)
    verdict = HOLDS if rising else (PARTLY if values[-1] > values[0] else FAILS)
    return Claim("a", "Overlap(K) of independently fine-tuned materials rises with K", verdict,
                 f"plain Overlap(K) {text} (paper: 8.35% at K=10, 39.25% at K=50)",
                 {"curve": curve, "k10": at.get(10.0), "k50": at.get(50.0)})


def _rel(a: float, b: float) -> float:
    return (a - b) / b if b else float("inf")


def claim_b(rows: Mapping[str, Row], dpt_reports: Sequence[Mapping[str, Any]],
            zero_reports: Sequence[Mapping[str, Any]] = ()) -> Claim:
    worst = max(r["overlap_percent"] for rep in dpt_reports for r in rep["results"])
    plan_gap = _rel(rows["DPT plan material"].mean["plan_ade"], rows["Plan fine-tune"].mean["plan_ade"])
    pred_gap = _rel(rows["DPT pred material"].mean["pred_ade"], rows["Pred fine-tune"].mean["pred_ade"])
    close = plan_gap <= 0.05 and pred_gap <= 0.05
    verdict = HOLDS if worst == 0 and close else (PARTLY if worst == 0 or close else FAILS)
    zeros = ""
    if zero_reports:
        curve = mean_curve(zero_reports)
        zeros = "; counting zeros as active (--count-zeros): " + ", ".join(f"K={k:g}%: {v:.2f}%" for k, v in curve)
    return Claim("b", "DPT materials have zero overlap and keep single-task performance close to plain fine-tunes",
                 verdict, f"max DPT Overlap(K) {worst:.2f}%{zeros}; own-task ADE vs plain fine-tune: plan "
                 f"{100 * plan_gap:+.1f}%, pred {100 * pred_gap:+.1f}%",
                 {"max_overlap": worst, "plan_gap": plan_gap, "pred_gap": pred_gap})


def better_count(a: Row, b: Row) -> tuple[int, int | None]:
    """Metrics where ``a`` has the lower mean, and where it is lower by more than both stds (None: one run)."""
    wins = [m for m in METRICS if a.mean[m] < b.mean[m]]
    if a.std is None or b.std is None:
        return len(wins), None
    return len(wins), len([m for m in wins if b.mean[m] - a.mean[m] > max(a.std[m], b.std[m])])


def _clear(count: int | None) -> str:
    return "" if count is None else f" ({count} by more than one std)"


def claim_c(rows: Mapping[str, Row], suffix: str = "") -> Claim:
    """``suffix``: the Sparse Merging rows to compare (``" (K=40%)"`` for "DPT + SM (K=40%)"; default the
    study's own K)."""
    ours = rows[f"DPT + SM{suffix}"]
    names = ("Task Arithmetic", "TIES", f"Sparse Merging{suffix}")
    counts = {name: better_count(ours, rows[name]) for name in names}
    ok = [n for n, (w, _) in counts.items() if w >= 5]
    verdict = HOLDS if len(ok) == len(counts) else (PARTLY if ok else FAILS)
    text = "; ".join(f"vs {n}: better on {w}/6{_clear(c)}" for n, (w, c) in counts.items())
    return Claim("c", "DPT + SM beats TA, TIES and SM without DPT on at least 5 of the 6 metrics", verdict, text,
                 {n: {"better": w, "clearly": c} for n, (w, c) in counts.items()})


def claim_d(rows: Mapping[str, Row]) -> Claim:
    wins, clear = better_count(rows["DPT + SM + JR"], rows["DPT + SM"])
    verdict = HOLDS if wins >= 5 else (PARTLY if wins >= 3 else FAILS)
    return Claim("d", "Joint Reasoning improves DPT + SM", verdict,
                 f"DPT + SM + JR better on {wins}/6 metrics{_clear(clear)}",
                 {"better": wins, "clearly": clear})


def _monotone(values: Sequence[float]) -> bool:
    return all(b >= a for a, b in itertools.pairwise(values))


def claim_e(sweep: Sequence[Mapping[str, Any]]) -> Claim:
    levels = [r["setting"] for r in sweep]
    plan = [r["metrics"]["plan_ade"] for r in sweep]
    pred = [r["metrics"]["pred_ade"] for r in sweep]
    both = _monotone(plan) and _monotone(pred)
    rise = plan[-1] > plan[0] and pred[-1] > pred[0]
    verdict = HOLDS if both and rise else (PARTLY if rise or both else FAILS)
    text = "; ".join(f"{100 * lv:g}%: plan {p:.4f}, pred {q:.4f}" for lv, p, q in zip(levels, plan, pred))
    return Claim("e", "more forced overlap degrades performance monotonically", verdict, f"DPT + SM at {text}",
                 {"levels": levels, "plan_ade": plan, "pred_ade": pred})


def claim_f(allocation: Sequence[Mapping[str, Any]], both: Mapping[str, Sequence[Mapping[str, Any]]]) -> Claim:
    by = {r["setting"]: r["metrics"] for r in allocation}
    ceiling = {t: min(r["both"][f"{t}_ade"] for r in both[t]) for t in ("plan", "pred")}
    small = {"plan": by["10:90"], "pred": by["90:10"]}
    medium = {"plan": by["25:75"], "pred": by["75:25"]}
    at10 = {t: small[t][f"{t}_ade"] <= ceiling[t] for t in small}
    at25 = {t: medium[t][f"{t}_ade"] <= ceiling[t] for t in medium}
    verdict = HOLDS if all(at10.values()) else (PARTLY if all(at25.values()) else FAILS)
    mid = by["50:50"]
    parts = []
    for t in ("plan", "pred"):
        cost = _rel(small[t][f"{t}_ade"], mid[f"{t}_ade"])
        parts.append(f"{t}: ADE {small[t][f'{t}_ade']:.4f} at a 10% share ({100 * cost:+.1f}% vs 50:50; 25% share "
                     f"{medium[t][f'{t}_ade']:.4f}), plain Both-Merged best {ceiling[t]:.4f}")
    return Claim("f", "a small allocation share costs a task less than the 'Both Merged' saturation suggests",
                 verdict, "; ".join(parts), {"ceiling": ceiling, "at10": at10, "at25": at25})


def claim_auto(key: str, statement: str, rows: Sequence[Mapping[str, Any]], auto_setting: Any,
               default_setting: Any) -> Claim:
    """``rows``: hand-picked settings with a test ``score``; ``auto_setting``: the one auto picked (or a row)."""
    hand = [r for r in rows if r["setting"] != "auto"]
    best = min(hand, key=lambda r: r["score"])
    auto = auto_setting if isinstance(auto_setting, Mapping) else next(r for r in rows if r["setting"] == auto_setting)
    default = next((r for r in hand if r["setting"] == default_setting), None)
    gap = _rel(auto["score"], best["score"])
    verdict = HOLDS if gap <= 0.001 else (PARTLY if default and auto["score"] <= default["score"] else FAILS)
    text = (f"auto picks {auto.get('pick', auto['setting'])} (test score {auto['score']:.4f}); best hand-picked "
            f"{_setting(best['setting'])} ({best['score']:.4f})")
    if default:
        text += f"; default {_setting(default_setting)} ({default['score']:.4f})"
    return Claim(key, statement, verdict, text, {"auto": auto["score"], "best": best["score"], "gap": gap})


def _setting(value: Any) -> str:
    return f"K={value:g}%" if isinstance(value, float) else str(value)
