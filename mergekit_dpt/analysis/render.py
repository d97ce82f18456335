"""Rich tables for an :class:`AnalysisReport`: Overlap(K) per K and a bar per layer group.

Task, group and tensor names come from files: they are escaped, never read as rich markup. The
layer-group table shows at most :data:`MAX_GROUP_ROWS` groups (``--json`` has all of them).
"""

from __future__ import annotations

from typing import Any

from mergekit_dpt.analysis.report import AnalysisReport, GroupCounts, percent_of

TASK_STYLES = ("bright_blue", "dark_orange", "green", "magenta", "cyan", "yellow", "bright_red", "white")
CONFLICT_STYLE = "bold red"
INACTIVE_STYLE = "grey35"
_BLOCK = "█"
MAX_GROUP_ROWS = 40


def _escape(text: str) -> str:
    from rich.markup import escape

    return escape(text)


def _fmt_k(k: float) -> str:
    return f"{k:g}%"


def bar(group: GroupCounts, tasks: list[str], width: int = 16) -> Any:
    """A stacked bar: each task's only-share, then conflict, then not-activated."""
    from rich.text import Text

    parts = [(group.only[t], TASK_STYLES[i % len(TASK_STYLES)]) for i, t in enumerate(tasks)]
    parts += [(group.conflict, CONFLICT_STYLE), (group.inactive, INACTIVE_STYLE)]
    total = max(group.num_params, 1)
    cells = _apportion([n for n, _ in parts], total, width)
    text = Text()
    for (_, style), count in zip(parts, cells):
        text.append((_BLOCK if style != INACTIVE_STYLE else "░") * count, style=style)
    return text


def _apportion(values: list[int], total: int, width: int) -> list[int]:
    """Largest-remainder rounding of ``values / total * width`` to integers summing to ``width``."""
    raw = [v * width / total for v in values]
    cells = [int(r) for r in raw]
    for i in sorted(range(len(raw)), key=lambda i: raw[i] - cells[i], reverse=True)[: width - sum(cells)]:
        cells[i] += 1
    return cells


def legend(tasks: list[str]) -> Any:
    from rich.text import Text

    text = Text("legend: ")
    for i, t in enumerate(tasks):  # Text.append takes plain text: no markup to escape
        text.append(_BLOCK * 2, style=TASK_STYLES[i % len(TASK_STYLES)])
        text.append(f" {t} only  ")
    text.append(_BLOCK * 2, style=CONFLICT_STYLE)
    text.append(" conflict  ")
    text.append("░░", style=INACTIVE_STYLE)
    text.append(" not activated")
    return text


def overlap_table(report: AnalysisReport) -> Any:
    from rich.table import Table

    table = Table(title="Overlap(K) = |claimed by 2+ tasks| / |claimed by any| (intersection over union)",
                  title_justify="left")
    table.add_column("K", justify="right")
    for t in report.tasks:
        table.add_column(f"{_escape(t)} active", justify="right")
    table.add_column("conflict", justify="right")
    table.add_column("union", justify="right")
    table.add_column("Overlap(K)", justify="right", style="bold")
    if len(report.tasks) == 2:
        table.add_column("same sign", justify="right")
    for r in report.results:
        row = [_fmt_k(r.k), *[f"{r.active[t]:,}" for t in report.tasks], f"{r.conflict:,}", f"{r.union:,}",
               f"{r.overlap_percent:.2f}%"]
        if len(report.tasks) == 2:
            agree = r.pairs[0].sign_agreement
            row.append("-" if agree is None else f"{100 * agree:.1f}%")
        table.add_row(*row)
    return table


def pairwise_table(report: AnalysisReport) -> Any:
    from rich.table import Table

    table = Table(title="pairwise overlap (IoU %) per K", title_justify="left")
    table.add_column("pair")
    for r in report.results:
        table.add_column(_fmt_k(r.k), justify="right")
    for p, pair in enumerate(report.results[0].pairs):
        table.add_row(_escape(f"{pair.a} / {pair.b}"), *[f"{r.pairs[p].overlap_percent:.2f}" for r in report.results])
    return table


def groups_table(report: AnalysisReport, width: int = 100, limit: int = MAX_GROUP_ROWS) -> Any:
    """One row per layer group (the first ``limit``; then one "... and N more groups" row)."""
    from rich import box
    from rich.table import Table

    table = Table(title="layer groups: share of each group's coordinates (bar) and the group's own overlap",
                  title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False)
    shown = report.group_order[:limit]
    name_width = min(max(len(g) for g in shown), 28)
    table.add_column("group", min_width=name_width, no_wrap=True)
    table.add_column("params", justify="right", no_wrap=True)
    n_k = len(report.results)
    bar_width = max(5, min(24, (width - name_width - 12 - 9 * n_k) // max(n_k, 1)))
    for r in report.results:
        table.add_column(f"K = {_fmt_k(r.k)}", no_wrap=True)
    for g_index, name in enumerate(shown):
        cells: list[Any] = [_escape(name), f"{report.results[0].groups[g_index].num_params:,}"]
        for r in report.results:
            group = r.groups[g_index]
            text = bar(group, report.tasks, bar_width)
            text.append(f" {group.overlap_percent:4.1f}%")
            cells.append(text)
        table.add_row(*cells)
    rest = report.results[0].groups[limit:]
    if rest:
        table.add_row(f"... and {len(rest):,} more groups", f"{sum(g.num_params for g in rest):,}",
                      *["(see --json)"] * n_k)
    return table


def render_report(report: AnalysisReport, console: Any) -> None:
    """Print the report: a header, the Overlap(K) table, pairwise overlaps, the layer-group bars."""
    names = " vs ".join(report.tasks)
    console.print(f"[bold]Skill-conflict analysis: {_escape(names)}[/bold]  ({report.num_params:,} coordinates, "
                  f"scope {report.scope}, rule {report.rule}, groups {report.group_source})")
    if len(report.tasks) == 2 and report.cosine[0][1] is not None:
        console.print(f"cosine similarity of the task vectors: {report.cosine[0][1]:.4f}")
    if report.skipped:
        console.print(f"[yellow]left out {len(report.skipped)} tensor(s) not held by every input: "
                      f"{_escape(', '.join(report.skipped[:6]))}{' ...' if len(report.skipped) > 6 else ''}[/yellow]")
    console.print(overlap_table(report))
    if len(report.tasks) > 2:
        console.print(pairwise_table(report))
        for r in report.results:
            share = percent_of(r.conflict, report.num_params)
            console.print(f"K = {_fmt_k(r.k)}: {share:.2f}% of all coordinates are claimed by two or more tasks")
    console.print(groups_table(report, console.width))
    console.print(legend(report.tasks))
