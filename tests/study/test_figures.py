"""Figures from result JSON, and the message when matplotlib is missing."""

from __future__ import annotations

from pathlib import Path

import pytest

from mergekit_dpt.errors import MergekitDPTError
from mergekit_dpt.study import figures as fig
from tests.study.helpers import study

LOG = [{"step": s, "phase": "growth", "groups": {t: {"embeddings": s, "local_former.layers.0": 2 * s,
                                                      "global_former.layers.0": 3 * s} for t in ("plan", "pred")}}
       for s in (1, 2, 3)]


def test_every_figure_is_written(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    overlap = study().overlap
    jobs = {"overlap.png": lambda p: fig.overlap_figure(overlap, p),
            "groups.png": lambda p: fig.groups_figure(overlap, [10.0, 50.0], p),
            "mask_evolution.png": lambda p: fig.mask_evolution_figure(LOG, p),
            "curves.png": lambda p: fig.curves_figure({"a": {"x": [(1.0, 2.0), (2.0, 3.0)]}}, p, xlabel="K",
                                                      ylabel="y")}
    written, message = fig.write_figures(jobs, tmp_path)
    assert message is None
    assert [p.name for p in written] == list(jobs)
    assert all(p.stat().st_size > 1000 and p.read_bytes()[:4] == b"\x89PNG" for p in written)


def test_mask_evolution_needs_growth_records(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    with pytest.raises(MergekitDPTError, match="growth"):
        fig.mask_evolution_figure([{"step": 1, "phase": "frozen"}], tmp_path / "x.png")


def test_without_matplotlib_a_message(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def missing() -> None:
        raise MergekitDPTError("--plot needs matplotlib, which is an optional extra")

    monkeypatch.setattr("mergekit_dpt.analysis.plot.require_matplotlib", missing)
    written, message = fig.write_figures({"a.png": lambda p: None}, tmp_path)
    assert written == [] and message is not None and "matplotlib" in message


def test_paper_group_names() -> None:
    assert fig.paper_group("local_former.layers.3") == "L3"
    assert fig.paper_group("global_former.layers.0") == "G0"
    assert fig.paper_group("embeddings") == "embed" and fig.paper_group("head") == "head"
