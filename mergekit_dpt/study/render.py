"""Tables of the study: a rich table for the terminal and markdown for the results files.

Columns follow the paper's Table 1/2: plan ADE, Col, FDE, MR | pred ADE, pred FDE, plus the ground-truth
plan's own collision rate on the same samples (``GT Col``; on ETH/UCY the ground truth "collides" at
0.6 m in 14-72% of samples, so Col means little without it). The best value of each metric among the
rows of kind ``method`` is bold; references (constant velocity, the pretrained model, single-task
fine-tunes and materials) are listed for comparison and never bold.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from mergekit_dpt.study.results import LABELS, METRICS, Row, best_values, is_best

COLUMNS = (*METRICS, "gt_collision_rate")


def cell(row: Row, metric: str, digits: int = 4) -> str:
    text = f"{row.mean[metric]:.{digits}f}"
    if row.std is not None:
        text += f" ± {row.std[metric]:.{digits}f}"
    return text


def rich_table(rows: Sequence[Row], title: str = "", digits: int = 4) -> Any:
    """A :class:`rich.table.Table` of the rows, the best value per metric in bold."""
    from rich.table import Table

    best = best_values(rows)
    table = Table(title=title or None, title_justify="left")
    table.add_column("method", justify="left")
    for metric in COLUMNS:
        table.add_column(LABELS[metric], justify="right", style="dim" if metric == "gt_collision_rate" else None)
    for row in rows:
        cells = []
        for metric in COLUMNS:
            text = cell(row, metric, digits)
            cells.append(f"[bold]{text}[/bold]" if is_best(row, metric, best) else text)
        name = row.name if row.kind == "method" else f"[italic]{row.name}[/italic]"
        table.add_row(name, *cells)
    return table


def markdown_table(rows: Sequence[Row], digits: int = 4, columns: Sequence[str] = COLUMNS) -> str:
    """A markdown table (bold best per metric among methods; references in italics)."""
    best = best_values(rows)
    head = "| method | " + " | ".join(LABELS[c] for c in columns) + " |"
    lines = [head, "|---|" + "---:|" * len(columns)]
    for row in rows:
        cells = []
        for metric in columns:
            text = cell(row, metric, digits)
            cells.append(f"**{text}**" if is_best(row, metric, best) else text)
        name = row.name if row.kind == "method" else f"*{row.name}*"
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown_grid(header: Sequence[str], body: Sequence[Sequence[Any]], digits: int = 4) -> str:
    """A plain markdown table from a header and rows of strings / numbers."""
    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.{digits}f}"
        return str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in body]
    return "\n".join(lines)


def overlap_lines(overlap: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """``Overlap(K)`` per K of each analysed pair of materials, one line each."""
    lines = []
    for name, report in overlap.items():
        curve = ", ".join(f"K={r['k']:g}%: {r['overlap_percent']:.2f}%" for r in report["results"])
        zeros = " (zeros count as active)" if report.get("zeros_active") else ""
        lines.append(f"Overlap(K) {name}{zeros}: {curve}")
    return lines
