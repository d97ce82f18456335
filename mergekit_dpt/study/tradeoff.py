"""The planning / prediction trade-off: every model as a point in the (plan ADE, pred ADE) plane.

:func:`tradeoff_points` turns aggregated rows (mean and std over seeds) into points and marks the
Pareto front (no other model is at least as good on both ADEs and better on one); :func:`tradeoff_figure`
draws them with error bars over seeds, the front as a step line, DPT models as squares. Lower-left is
better: a merge that keeps both skills sits near the front, close to the two fine-tunes' own ADEs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mergekit_dpt.io.owned_files import write_figure
from mergekit_dpt.study.results import Row


@dataclass(frozen=True)
class TradeoffPoint:
    name: str
    plan_ade: float  # mean over runs (m)
    pred_ade: float
    plan_std: float  # std over runs (0 for one run)
    pred_std: float
    dpt: bool
    kind: str  # "reference" or "method"
    pareto: bool  # on the Pareto front of all points


def pareto_flags(xy: Sequence[tuple[float, float]]) -> list[bool]:
    """For each (x, y) (lower is better in both), whether no other point dominates it."""
    flags = []
    for i, (x, y) in enumerate(xy):
        dominated = any(
            (u <= x and v <= y) and (u < x or v < y) for j, (u, v) in enumerate(xy) if j != i
        )
        flags.append(not dominated)
    return flags


def tradeoff_points(rows: Sequence[Row]) -> list[TradeoffPoint]:
    """One point per row, in the rows' order, with its Pareto flag."""
    xy = [(r.mean["plan_ade"], r.mean["pred_ade"]) for r in rows]
    front = pareto_flags(xy)
    points = []
    for r, on_front in zip(rows, front):
        std = r.std or {}
        points.append(TradeoffPoint(r.name, r.mean["plan_ade"], r.mean["pred_ade"], float(std.get("plan_ade", 0.0)),
                                    float(std.get("pred_ade", 0.0)), r.dpt, r.kind, on_front))
    return points


def front_line(points: Sequence[TradeoffPoint]) -> list[tuple[float, float]]:
    """The Pareto front as a staircase through its points, sorted by plan ADE."""
    front = sorted((p.plan_ade, p.pred_ade) for p in points if p.pareto)
    line: list[tuple[float, float]] = []
    for x, y in front:
        if line:
            line.append((x, line[-1][1]))
        line.append((x, y))
    return line


def tradeoff_figure(rows: Sequence[Row], path: Path, title: str = "") -> list[TradeoffPoint]:
    """Draws ``path`` (through the toolkit's owned-file writer) and returns the points it drew."""
    from mergekit_dpt.study.figures import _plt

    plt = _plt()
    points = tradeoff_points(rows)
    fig, ax = plt.subplots(figsize=(7.0, 5.2))
    line = front_line(points)
    ax.plot([p[0] for p in line], [p[1] for p in line], "-", color="#999999", lw=1.2, zorder=1,
            label="Pareto front (* = on it)")
    colours = plt.get_cmap("tab20")
    for i, p in enumerate(points):
        _draw_point(ax, p, colours(i % 20))
    ax.set_xlabel("plan ADE (m), robot's future: lower is better  (triangles: references, squares: DPT)")
    ax.set_ylabel("pred ADE (m), people's futures: lower is better")
    n = max((r.n for r in rows), default=1)
    bars = f"error bars: std over {n} seeds" if n > 1 else "one seed (no error bars)"
    ax.set_title((title + "\n" if title else "") + f"every model on the test split; {bars}", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    fig.tight_layout()
    write_figure(fig, path)
    plt.close(fig)
    return points


def _draw_point(ax: Any, p: TradeoffPoint, colour: Any) -> None:
    marker = "s" if p.dpt else ("o" if p.kind == "method" else "^")
    label = p.name + (" *" if p.pareto else "")
    ax.errorbar([p.plan_ade], [p.pred_ade], xerr=[p.plan_std], yerr=[p.pred_std], fmt=marker, color=colour,
                ms=7 if p.pareto else 5, mec="black" if p.pareto else colour, capsize=2, lw=0.8, label=label,
                zorder=3)
