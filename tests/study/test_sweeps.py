"""The sensitivity sweeps on a micro configuration: rows per setting and K, reuse of trained runs,
``--k auto`` on the validation split, and "Both Merged" against the single-task merge."""

from __future__ import annotations

import pytest

from mergekit_dpt.study import Reporter, StudyConfig, Workspace, make_spec
from mergekit_dpt.study import sweeps as sw
from mergekit_dpt.study.merging import Materials
from mergekit_dpt.study.stages import finetune_task, pretrain_base, run_dpt
from tests.study.helpers import MICRO


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Workspace, Materials, Materials]:
    root = tmp_path_factory.mktemp("sweeps")
    cfg = StudyConfig.for_mode("quick", **MICRO)
    ws = Workspace(cfg, make_spec(cfg), root / "work", Reporter(enabled=False), cache_dir=root / "cache")
    base = pretrain_base(ws, ws.work / "pretrained.safetensors")
    plain = Materials(base, finetune_task(ws, base, "plan", ws.work / "seed0" / "plan.safetensors"),
                      finetune_task(ws, base, "pred", ws.work / "seed0" / "pred.safetensors"), False)
    run_dpt(ws, base, ws.work / "seed0" / "dpt")
    return ws, plain, Materials.from_dpt(ws.work / "seed0" / "dpt")


def test_dpt_sweep_rows_per_setting_and_k(trained: tuple[Workspace, Materials, Materials]) -> None:
    ws, plain, _ = trained
    rows = sw.dpt_sweep(ws, plain.base, "allocation", ["50:50", "25:75"], ks=[1.0, 40.0])
    assert [(r["setting"], r["k"]) for r in rows] == [("50:50", 1.0), ("50:50", 40.0), ("25:75", 1.0),
                                                      ("25:75", 40.0)]
    assert rows[2]["shares"] == pytest.approx({"plan": 0.25, "pred": 0.75})
    assert not (ws.work / "seed0" / "dpt-allocation-50-50").exists()  # the config's own run is reused
    assert (ws.work / "seed0" / "dpt-allocation-25-75" / "plan.safetensors").is_file()
    # a larger K merges more of each material: the merged model moves further from the pretrained one
    assert rows[0]["metrics"] != rows[1]["metrics"]
    assert sw.at_k(rows, 40.0, 1.0) == [rows[1], rows[3]]
    assert sw.at_k([{"setting": "x"}], 1.0, 1.0) == [{"setting": "x"}]  # rows of older runs carry no k


def test_k_sweep_and_auto_k(trained: tuple[Workspace, Materials, Materials]) -> None:
    ws, plain, dpt = trained
    out = sw.k_sweep(ws, plain, dpt, ks=[1.0, 100.0])
    for name in ("plain", "dpt"):
        assert [r["setting"] for r in out[name]["rows"]] == [1.0, 100.0]
        auto = out[name]["auto"]
        assert auto["best"] in (1.0, 100.0)
        assert auto["best"] == float(min(auto["scores"], key=lambda k: auto["scores"][k]))  # JSON keys: str
        assert auto["test"]["setting"] == auto["best"]


def test_both_merged_rows(trained: tuple[Workspace, Materials, Materials]) -> None:
    ws, plain, _ = trained
    out = sw.both_merged(ws, plain, ks=[10.0, 100.0], other=40.0)
    assert set(out) == {"plan", "pred"}
    for rows in out.values():
        assert [r["k"] for r in rows] == [10.0, 100.0]
        assert all(r["single"] != r["both"] for r in rows)  # the other task's vector changes the merge
