"""``dptmerge demo``: help, the report rendering, and (slow) the whole quick run on a fresh folder."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from mergekit_dpt.cli import main
from mergekit_dpt.cli.demo_cmd import _print_report, _write_outputs
from mergekit_dpt.study import StudyResult
from mergekit_dpt.study.results import METRICS
from tests.study.helpers import study


@pytest.fixture(autouse=True)
def keep_threads() -> Iterator[None]:
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def test_help_lists_the_options() -> None:
    result = CliRunner().invoke(main, ["demo", "-h"], catch_exceptions=False)
    assert result.exit_code == 0
    assert all(o in result.output for o in ("--quick", "--out", "--work", "--json", "--device", "--threads", "--jobs"))
    assert "demo" in CliRunner().invoke(main, ["--help"]).output


def test_report_and_outputs_from_a_result(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    result = study()
    _print_report(result)
    out = capsys.readouterr().out
    assert "DPT + SM + JR" in out and "Overlap(K) plain" in out and "claim (c)" in out
    notes = _write_outputs(result, tmp_path)
    assert (tmp_path / "results.json").is_file() and "| method |" in (tmp_path / "table.md").read_text()
    if not notes:
        assert {"overlap.png", "groups.png"} <= {p.name for p in tmp_path.iterdir()}


def test_bad_option_is_a_usage_error() -> None:
    result = CliRunner().invoke(main, ["demo", "--device", "tpu"])
    assert result.exit_code == 2


@pytest.mark.slow
def test_quick_demo_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "out"
    result = CliRunner().invoke(main, ["demo", "--quick", "--out", str(out), "--json", "--quiet"],
                                catch_exceptions=False)
    assert result.exit_code == 0, result.output
    printed = StudyResult.from_json(json.loads(result.stdout))
    saved = StudyResult.from_json(json.loads((out / "results.json").read_text()))
    assert printed.methods == saved.methods and printed.config["mode"] == "quick"
    names = {m.name for m in saved.methods}
    assert {"Ensemble", "Task Arithmetic", "DPT + TA", "TIES", "DPT + TIES", "Sparse Merging", "DPT + SM",
            "DPT + SM + JR", "PCGrad", "CAGrad"} <= names
    assert all(m.metrics[k] >= 0 for m in saved.methods for k in METRICS)
    assert all(r["overlap_percent"] == 0 for r in saved.overlap["dpt"]["results"])
    assert {"table.md", "results.json"} <= {p.name for p in out.iterdir()}
