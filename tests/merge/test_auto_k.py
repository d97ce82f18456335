"""--k auto: the best-scoring candidate K is chosen, every score is reported, ties go to the smaller K."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from mergekit_dpt.cli import main
from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge.api import merge
from mergekit_dpt.merge.auto import choose_k, parse_candidates
from tests.helpers import write

BASE = {"w": torch.zeros(100)}
PLAN = {"w": torch.linspace(0.01, 1.0, 100)}  # |tau| grows with the index


def _target_score(target: torch.Tensor):
    return lambda sd: float((sd["w"] - target).abs().sum())


def test_choose_k_finds_the_k_that_reproduces_a_known_merge() -> None:
    target = merge("sparse", BASE, [PLAN], k=20).to_dict()["w"]
    chosen = choose_k("sparse", BASE, [PLAN], _target_score(target), candidates=[1, 5, 20, 40])
    assert chosen.best == 20.0
    assert chosen.scores[20.0] == 0.0 and chosen.scores[1.0] > chosen.scores[5.0] > 0
    flat = choose_k("sparse", BASE, [PLAN], lambda sd: 1.0, candidates="10,2")
    assert flat.best == 2.0  # ties go to the sparser merge


def test_choose_k_errors() -> None:
    with pytest.raises(ParameterError, match="no mask ratio"):
        choose_k("task_arithmetic", BASE, [PLAN], lambda sd: 0.0)
    with pytest.raises(ParameterError, match="finite"):
        choose_k("sparse", BASE, [PLAN], lambda sd: float("nan"), candidates=[1])
    with pytest.raises(ParameterError):
        parse_candidates("1,abc")
    with pytest.raises(ParameterError):
        parse_candidates([0])


def test_cli_k_auto_with_a_module_score(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    base, plan = write(tmp_path / "base.safetensors", BASE), write(tmp_path / "plan.safetensors", PLAN)
    target = merge("sparse", BASE, [PLAN], k=5).to_dict()["w"]
    (tmp_path / "myscore.py").write_text(
        "import torch\n"
        f"TARGET = torch.tensor({target.tolist()})\n"
        "def score(sd):\n    return float((sd['w'] - TARGET).abs().sum())\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop("myscore", None)
    out = tmp_path / "auto.safetensors"
    result = CliRunner().invoke(main, ["merge", "--method", "sparse", "--k", "auto", "--score", "myscore:score",
                                       "--k-candidates", "1,5,20", "--base", str(base), str(plan), "-o", str(out),
                                       "--json"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    payload = json.loads(result.output)
    assert payload["auto_k"]["best"] == 5.0 and set(payload["auto_k"]["scores"]) == {"1.0", "5.0", "20.0"}
    bad = CliRunner().invoke(main, ["merge", "--method", "sparse", "--k", "auto", "--base", str(base), str(plan),
                                    "-o", str(out)])
    assert bad.exit_code == 2 and "--score" in bad.output
