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

    table = Table(title=title or None, title_justify="left")
    table.add_column("method", justify="left")
    for metric in COLUMNS:
        table.add_column(LABELS[metric], justify="right", style="dim" if metric == "gt_collision_rate" else None)
    for name, cells in _styled(rows, COLUMNS, digits, "[bold]{}[/bold]", "[italic]{}[/italic]"):
        table.add_row(name, *cells)
    return table


def markdown_table(rows: Sequence[Row], digits: int = 4, columns: Sequence[str] = COLUMNS) -> str:
    """A markdown table (bold best per metric among methods; references in italics)."""
    head = "| method | " + " | ".join(LABELS[c] for c in columns) + " |"
    lines = [head, "|---|" + "---:|" * len(columns)]
    lines += [f"| {name} | " + " | ".join(cells) + " |"
              for name, cells in _styled(rows, columns, digits, "**{}**", "*{}*")]
    return "\n".join(lines)


def _styled(rows: Sequence[Row], columns: Sequence[str], digits: int, bold: str, italic: str
            ) -> list[tuple[str, list[str]]]:
    """Each row's name (``italic`` for references) and cells (``bold`` for the best per metric among methods)."""
    best = best_values(rows)
    return [(row.name if row.kind == "method" else italic.format(row.name),
             [bold.format(cell(row, m, digits)) if is_best(row, m, best) else cell(row, m, digits) for m in columns])
            for row in rows]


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
