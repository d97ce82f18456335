"""tradeoff.png's data: points, error bars over seeds, the Pareto front; and the demo's closing lines."""

from __future__ import annotations

import itertools
import statistics
from pathlib import Path

import pytest

from mergekit_dpt.errors import OutputError
from mergekit_dpt.study import aggregate
from mergekit_dpt.study.story import closing_lines, gain
from mergekit_dpt.study.tradeoff import front_line, pareto_flags, tradeoff_figure, tradeoff_points
from tests.study.helpers import study


def test_pareto_flags_by_hand() -> None:
    xy = [(1.0, 5.0), (2.0, 2.0), (3.0, 1.0), (3.0, 3.0), (2.0, 2.0), (4.0, 4.0)]
    # (3, 3) is dominated by (2, 2); (4, 4) by everything but (1, 5); equal points do not dominate each other
    assert pareto_flags(xy) == [True, True, True, False, True, False]


def test_points_carry_means_stds_over_seeds_and_the_front() -> None:
    runs = [study(0, 0.0), study(1, 0.02), study(2, 0.07)]
    rows = aggregate(runs)
    points = {p.name: p for p in tradeoff_points(rows)}
    assert set(points) == {r.name for r in rows}
    ta = [r.method("Task Arithmetic").metrics for r in runs]
    p = points["Task Arithmetic"]
    assert p.plan_ade == pytest.approx(statistics.fmean(m["plan_ade"] for m in ta))
    assert p.pred_std == pytest.approx(statistics.stdev(m["pred_ade"] for m in ta))
    # helpers.study: plan FT (0.40, 0.45), pred FT (0.48, 0.35), DPT + SM + JR (0.42, 0.37), DPT plan (0.41, 0.45)
    # JR dominates DPT + SM (0.43, 0.38), TIES, TA and SM; the fine-tunes dominate their DPT materials
    assert {n for n, q in points.items() if q.pareto} == {"Plan fine-tune", "Pred fine-tune", "DPT + SM + JR"}
    assert not points["Task Arithmetic"].pareto and points["DPT + SM"].dpt
    line = front_line(list(points.values()))
    assert line[0] == (points["Plan fine-tune"].plan_ade, points["Plan fine-tune"].pred_ade)
    assert line[-1] == (points["Pred fine-tune"].plan_ade, points["Pred fine-tune"].pred_ade)
    assert all(b[0] >= a[0] and b[1] <= a[1] for a, b in itertools.pairwise(line))  # a staircase down-right


def test_figure_is_written_as_an_owned_file(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    rows = aggregate([study(0), study(1, 0.01)])
    path = tmp_path / "tradeoff.png"
    points = tradeoff_figure(rows, path, "test")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and len(points) == len(rows)
    tradeoff_figure(rows, path)  # its own file: replaced
    foreign = tmp_path / "mine.png"
    foreign.write_bytes(b"not the toolkit's")
    with pytest.raises(OutputError):
        tradeoff_figure(rows, foreign)


def test_closing_lines_state_the_numbers() -> None:
    names = {"Pretrained (joint)": (0.50, 0.50), "Plan fine-tune": (0.40, 0.55), "Pred fine-tune": (0.56, 0.40),
             "Task Arithmetic": (0.45, 0.44), "TIES": (0.46, 0.45), "Sparse Merging": (0.44, 0.43),
             "DPT + SM": (0.43, 0.42)}
    lines = closing_lines(aggregate([study(names=names)]), encoder_cosine=-0.12)
    assert len(lines) == 3
    assert gain(0.5, 0.4) == pytest.approx(20.0)
    assert lines[0].startswith("Fine-tuning specialised") and "(+20.0%)" in lines[0] and "0.4000" in lines[0]
    assert lines[1].startswith("Plain merging interferes") and "-0.12" in lines[1]
    assert lines[2].startswith("DPT + SM beats TA, TIES and SM") and "0.4300 / 0.4200" in lines[2]
    slight = {**names, "Plan fine-tune": (0.49, 0.55)}
    assert closing_lines(aggregate([study(names=slight)]))[0].startswith("Fine-tuning specialised only a little")
    worse = {**names, "DPT + SM": (0.47, 0.42)}
    assert "does not beat" in closing_lines(aggregate([study(names=worse)]))[2]
