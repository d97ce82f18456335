"""The study's figures (matplotlib, the optional ``plot`` extra), drawn from result JSON.

* :func:`overlap_figure` — Overlap(K) of the plain and the DPT task vectors (the paper's Fig. 4a);
* :func:`groups_figure` — per layer group, the share of plan-only / pred-only / conflict / not
  activated coordinates at K = 10% and 50%, plain and DPT (Fig. 4b/c);
* :func:`mask_evolution_figure` — |M_t| per layer group over the DPT growth steps, from ``log.jsonl``;
* :func:`curves_figure` — any family of curves (the K sweep, "Both Merged" against single-task merges).

:func:`write_figures` draws what it can and returns the paths, or a message when matplotlib is missing.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from mergekit_dpt.errors import MergekitDPTError
from mergekit_dpt.io.owned_files import write_figure

COLORS = {"plan": "#1f77b4", "pred": "#ff7f0e", "conflict": "#d62728", "inactive": "#d9d9d9"}
_LAYER = re.compile(r"^(local|global)_former\.layers\.(\d+)$")


def paper_group(name: str) -> str:
    """The paper's name of an automatic layer group (``local_former.layers.3`` -> ``L3``)."""
    match = _LAYER.match(name)
    if match:
        return ("L" if match.group(1) == "local" else "G") + match.group(2)
    return {"embeddings": "embed"}.get(name, name)


def _plt() -> Any:
    from mergekit_dpt.analysis.plot import require_matplotlib

    return require_matplotlib()


def overlap_figure(overlap: Mapping[str, Mapping[str, Any]], path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.2, 3.8))
    styles = {"plain": ("fine-tuned (no DPT)", "-", "o"), "dpt": ("DPT materials", "-", "s"),
              "dpt_count_zeros": ("DPT, zeros counted as active", ":", "^")}
    for name, report in overlap.items():
        label, line, marker = styles.get(name, (name, "--", "."))
        ks = [r["k"] for r in report["results"]]
        ax.plot(ks, [r["overlap_percent"] for r in report["results"]], line, marker=marker, label=label)
    ax.set_xlabel("mask ratio K (%)")
    ax.set_ylabel("Overlap(K) (%)  = |plan ∩ pred| / |plan ∪ pred|")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Skill conflict between the plan and pred task vectors", fontsize=9)
    fig.tight_layout()
    write_figure(fig, path)
    plt.close(fig)


def groups_figure(overlap: Mapping[str, Mapping[str, Any]], ks: Sequence[float], path: Path) -> None:
    plt = _plt()
    names = [n for n in ("plain", "dpt") if n in overlap]
    fig, axes = plt.subplots(len(names), len(ks), figsize=(3.6 * len(ks), 3.2 * len(names)), squeeze=False)
    for i, name in enumerate(names):
        by_k = {r["k"]: r for r in overlap[name]["results"]}
        for j, k in enumerate(ks):
            ax, result = axes[i][j], by_k.get(float(k))
            if result is None:
                ax.set_visible(False)
                continue
            _stacked_bars(ax, result["groups"])
            ax.set_title(f"{'DPT' if name == 'dpt' else 'no DPT'}, K = {k:g}% (Overlap "
                         f"{result['overlap_percent']:.2f}%)", fontsize=9)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=8, loc="lower center", ncol=len(labels), frameon=False)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    write_figure(fig, path)
    plt.close(fig)


def _stacked_bars(ax: Any, groups: Sequence[Mapping[str, Any]]) -> None:
    labels = [g["name"] for g in groups]
    series = [("Plan skill", COLORS["plan"], [g["only"].get("plan", 0) for g in groups]),
              ("Pred skill", COLORS["pred"], [g["only"].get("pred", 0) for g in groups]),
              ("Skill conflict", COLORS["conflict"], [g["conflict"] for g in groups]),
              ("Not activated", COLORS["inactive"], [g["inactive"] for g in groups])]
    bottom = [0.0] * len(groups)
    for label, color, counts in series:
        share = [100 * c / max(g["num_params"], 1) for c, g in zip(counts, groups)]
        ax.bar(range(len(groups)), share, bottom=bottom, color=color, label=label, width=0.8)
        bottom = [b + s for b, s in zip(bottom, share)]
    ax.set_xticks(range(len(groups)))
    ax.set_xticklabels(labels, rotation=90, fontsize=7)
    ax.set_ylim(0, 100)
    ax.set_ylabel("share of the group (%)", fontsize=8)


def mask_evolution_figure(log: Sequence[Mapping[str, Any]], path: Path) -> None:
    """|M_t| per layer group (coordinates owned) over the growth steps of a DPT log (the paper's Fig. 6)."""
    plt = _plt()
    growth = [r for r in log if r.get("phase") == "growth" and "groups" in r]
    if not growth:
        raise MergekitDPTError("the DPT log has no growth-step records with group counts")
    tasks = list(growth[0]["groups"])
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.6 * len(tasks), 3.6), squeeze=False, sharey=True)
    steps = [r["step"] for r in growth]
    for ax, task in zip(axes[0], tasks):
        for group in growth[0]["groups"][task]:
            ax.plot(steps, [r["groups"][task][group] for r in growth], label=paper_group(group))
        ax.set_title(f"{task} mask, growth phase", fontsize=9)
        ax.set_xlabel("DPT step")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("coordinates owned")
    axes[0][-1].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    write_figure(fig, path)
    plt.close(fig)


def curves_figure(panels: Mapping[str, Mapping[str, Sequence[tuple[float, float]]]], path: Path, *,
                  xlabel: str, ylabel: str) -> None:
    """One panel per key; in each, one line per curve name, points (x, y). Curves whose name mentions DPT are
    dashed and share the colour of their plain twin (the same name without the DPT part)."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 3.6), squeeze=False)
    for ax, (title, curves) in zip(axes[0], panels.items()):
        colours: dict[str, str] = {}
        for name, points in curves.items():
            dpt = bool(re.search(r"\bdpt\b", name, re.IGNORECASE)) and not re.search(r"\bno dpt\b", name, re.I)
            twin = re.sub(r"\s*[(,]?\s*\b(dpt|plain|no dpt)\b\)?", "", name, flags=re.IGNORECASE)
            colour = colours.setdefault(twin, f"C{len(colours) % 10}")
            ax.plot([p[0] for p in points], [p[1] for p in points], marker="s" if dpt else "o",
                    linestyle="--" if dpt else "-", color=colour, label=name)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    write_figure(fig, path)
    plt.close(fig)


def write_figures(jobs: Mapping[str, Callable[[Path], None]], out: Path) -> tuple[list[Path], str | None]:
    """Run ``name -> draw(path)`` jobs into ``out``; without matplotlib, return the message instead."""
    try:
        _plt()
    except MergekitDPTError as exc:
        return [], f"figures skipped: {exc}"
    written = []
    for name, draw in jobs.items():
        path = out / name
        draw(path)
        written.append(path)
    return written, None
