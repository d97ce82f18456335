"""Figures of an analysis: stacked bars per layer group for each K, and the Overlap(K) curve."""

from __future__ import annotations

import os
from typing import Any

from mergekit_dpt.analysis.report import AnalysisReport
from mergekit_dpt.errors import MergekitDPTError
from mergekit_dpt.io.owned_files import write_figure

_TASK_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#17becf", "#bcbd22", "#8c564b", "#e377c2")
_CONFLICT = "#d62728"
_INACTIVE = "#d9d9d9"


def require_matplotlib() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise MergekitDPTError(
            "--plot needs matplotlib, which is an optional extra: pip install 'mergekit-dpt[plot]'"
        ) from None
    return plt


def plot_report(report: AnalysisReport, path: str | os.PathLike[str]) -> None:
    """Write a PNG (or any format matplotlib infers from the suffix) of the report."""
    plt = require_matplotlib()
    n_k = len(report.results)
    fig, axes = plt.subplots(1, n_k + 1, figsize=(3.2 * (n_k + 1) + 1, 4.2), squeeze=False)
    groups = report.group_order
    for ax, result in zip(axes[0][:n_k], report.results):
        bottoms = [0.0] * len(groups)
        series = [(f"{t} only", _TASK_COLORS[i % len(_TASK_COLORS)], [g.only[t] for g in result.groups])
                  for i, t in enumerate(report.tasks)]
        series += [("conflict", _CONFLICT, [g.conflict for g in result.groups]),
                   ("not activated", _INACTIVE, [g.inactive for g in result.groups])]
        for label, color, counts in series:
            shares = [100 * c / max(g.num_params, 1) for c, g in zip(counts, result.groups)]
            ax.bar(range(len(groups)), shares, bottom=bottoms, color=color, label=label, width=0.8)
            bottoms = [b + s for b, s in zip(bottoms, shares)]
        ax.set_title(f"K = {result.k:g}%  (Overlap {result.overlap_percent:.2f}%)", fontsize=9)
        ax.set_xticks(range(len(groups)))
        ax.set_xticklabels(groups, rotation=90, fontsize=7)
        ax.set_ylim(0, 100)
    axes[0][0].set_ylabel("share of the group's coordinates (%)", fontsize=8)
    axes[0][0].legend(fontsize=7, loc="lower left")
    curve = axes[0][n_k]
    ks = [r.k for r in report.results]
    curve.plot(ks, [r.overlap_percent for r in report.results], marker="o", color="black", label="Overlap(K)")
    if len(report.tasks) > 2:
        for p, pair in enumerate(report.results[0].pairs):
            curve.plot(ks, [r.pairs[p].overlap_percent for r in report.results], marker=".", linewidth=0.8,
                       label=f"{pair.a}/{pair.b}")
    curve.set_xlabel("mask ratio K (%)")
    curve.set_ylabel("Overlap(K) (%)")
    curve.set_title("Overlap(K)", fontsize=9)
    curve.grid(alpha=0.3)
    curve.legend(fontsize=7)
    fig.suptitle(" vs ".join(report.tasks) + f" ({report.num_params:,} coordinates, scope {report.scope})", fontsize=10)
    fig.tight_layout()
    write_figure(fig, path)
    plt.close(fig)
