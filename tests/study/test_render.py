"""Tables: best value per metric in bold among methods, references never bold, mean ± std."""

from __future__ import annotations

from rich.console import Console

from mergekit_dpt.study import aggregate
from mergekit_dpt.study.render import markdown_grid, markdown_table, overlap_lines, rich_table
from tests.study.helpers import study


def test_markdown_bolds_the_best_method_per_metric() -> None:
    text = markdown_table(aggregate([study()]))
    lines = {line.split("|")[1].strip(): line for line in text.splitlines()[2:]}
    assert "**0.4200**" in lines["DPT + SM + JR"]  # best plan ADE among methods
    assert "**" not in lines["*Plan fine-tune*"]  # a reference, though its plan ADE is lower
    assert lines["*Constant velocity*"].startswith("| *Constant velocity*")
    assert text.splitlines()[0].startswith("| method | plan ADE | Col | FDE | MR | pred ADE | pred FDE | GT Col")
    assert sum(line.count("**") for line in lines.values()) == 2 * (5 + 5)  # Col: a five-way tie, all bold


def test_markdown_shows_mean_and_std() -> None:
    text = markdown_table(aggregate([study(0, 0.0), study(1, 0.02)]))
    assert "0.4300 ± 0.0141" in text


def test_rich_table_bold_markup() -> None:
    console = Console(record=True, width=200)
    console.print(rich_table(aggregate([study()]), "title"))
    out = console.export_text()
    assert "DPT + SM + JR" in out and "GT Col" in out and "0.4200" in out
    table = rich_table(aggregate([study()]))
    cells = [c for col in table.columns for c in col._cells]
    assert "[bold]0.4200[/bold]" in cells


def test_grid_and_overlap_lines() -> None:
    grid = markdown_grid(["a", "b"], [[1, 0.5]])
    assert grid.splitlines() == ["| a | b |", "|---|---|", "| 1 | 0.5000 |"]
    lines = overlap_lines(study().overlap)
    assert lines[0] == "Overlap(K) plain: K=10%: 8.00%, K=50%: 35.00%"
