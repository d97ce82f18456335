"""The pieces of ``benchmarks/reproduce.py`` that need no training: options, caching, report sections."""

from __future__ import annotations

import importlib.util
import sys
from dataclasses import replace
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.study import aggregate
from mergekit_dpt.study import report as rp
from tests.study.helpers import metrics, study

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "reproduce.py"


@pytest.fixture(scope="module")
def reproduce() -> ModuleType:
    spec = importlib.util.spec_from_file_location("reproduce_script", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_config_from_options(reproduce: ModuleType, monkeypatch: pytest.MonkeyPatch) -> None:
    argv = ["reproduce.py", "--data", "eth_ucy:/x", "--stride", "8", "--set", "sm_k=2", "--set", "allocation=25:75",
            "--set", "forecaster_term=paper"]
    monkeypatch.setattr(sys, "argv", argv)
    cfg = reproduce.build_config(reproduce.parse_args())
    assert (cfg.mode, cfg.stride, cfg.sm_k, cfg.allocation, cfg.forecaster_term) == ("eth_ucy", 8, 2, "25:75", "paper")
    monkeypatch.setattr(sys, "argv", [*argv[:3], "--set", "smk=2"])
    with pytest.raises(ParameterError, match="smk"):
        reproduce.build_config(reproduce.parse_args())


def test_cached_json_recomputes_only_for_a_new_key(reproduce: ModuleType, tmp_path: Path) -> None:
    calls: list[int] = []

    def compute() -> dict[str, Any]:
        calls.append(1)
        return {"n": len(calls)}

    path = tmp_path / "x.json"
    assert reproduce.cached_json(path, {"a": 1}, compute) == {"n": 1}
    assert reproduce.cached_json(path, {"a": 1}, compute) == {"n": 1}
    assert reproduce.cached_json(path, {"a": 2}, compute) == {"n": 2}


def test_report_sections() -> None:
    runs = {"hotel": [study(0), study(1, 0.01)], "zara1": [study(0, 0.02)]}
    rows = rp.fold_rows(runs, ["DPT + SM", "TIES"])
    text = rp.tables_section("Table 2", rows)
    assert "### hotel (mean ± std over 2 seeds)" in text and "### average over folds" in text
    avg = rp.average_rows(rows)
    assert avg[0].mean["plan_ade"] == pytest.approx((0.435 + 0.45) / 2)
    sweep = [{"setting": 0.1, "metrics": metrics(), "score": 2.0, "shares": {"plan": 0.5, "pred": 0.5}}]
    assert "| 10% | 0.50/0.50 |" in rp.sweep_table(sweep, "forced overlap")
    both = {"plan": [{"k": 10.0, "single": metrics(0.5), "both": metrics(0.6)}],
            "pred": [{"k": 10.0, "single": metrics(pred=0.4), "both": metrics(pred=0.5)}]}
    assert "| plan | 10 | 0.5000 | 0.6000 |" in rp.both_table(both, "plain")
    assert aggregate(runs["hotel"])[0].n == 2


def test_pretraining_table_has_val_columns() -> None:
    rows = [{"setting": "constant velocity", "metrics": metrics()},
            {"setting": "none (pure ADE)", "metrics": metrics(0.4), "val": metrics(0.45, 0.35)}]
    text = rp.pretraining_table(rows)
    assert "| constant velocity | 0.5000 |" in text and text.rstrip().endswith("| 0.4500 | 0.3500 |")


def test_overlap_table_per_fold() -> None:
    runs = {"hotel": [study(0), study(1)]}
    text = rp.overlap_table(runs, "plain")
    assert text.splitlines()[0] == "| fold | K=10% | K=50% |"
    assert "| hotel | 8.00 ± 0.00 | 35.00 ± 0.00 |" in text


def test_long_claims_and_results(reproduce: ModuleType) -> None:
    one, two = study(0), study(1, 0.01)
    for run in (one, two):  # the study's K = 40% rows, named as reproduce.high_k_rows names them
        run.methods += [replace(m, name=m.name + reproduce.HIGH_SUFFIX) for m in run.methods
                        if m.name in ("Sparse Merging", "DPT + SM")]
        run.config["finetune_epochs"] = 12
    doc = {"config": {"sm_k": 1.0}, "investigations": {"hotel": {"long": [one.to_json(), two.to_json()]}}}
    assert [r.seed for r in reproduce._results(doc["investigations"]["hotel"]["long"])] == [0, 1]
    assert [r.seed for r in reproduce._results(one.to_json())] == [0]
    claims = reproduce._long_claims(doc)
    assert set(claims) == {"hotel, 12 epochs, 2 seed(s), K=1%", "hotel, 12 epochs, 2 seed(s), K=40%"}
    assert "Sparse Merging (K=40%)" in claims["hotel, 12 epochs, 2 seed(s), K=40%"].evidence


def test_alignment_table(reproduce: ModuleType) -> None:
    rows = [{"cosine": 0.3, "plan_norm": 1.0, "pred_norm": 2.0, "coordinates": 1000},
            {"cosine": 0.5, "plan_norm": 1.0, "pred_norm": 2.0, "coordinates": 1000}]
    text = reproduce.alignment_table({"hotel": rows})
    assert "| hotel | 0.400 ± 0.141 | 1.000 ± 0.000 | 2.000 ± 0.000 | 1,000 |" in text
