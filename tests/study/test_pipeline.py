"""The pipeline on a micro configuration (a few batches per stage): every method, caching, JR masks."""

from __future__ import annotations

from pathlib import Path

import torch

from mergekit_dpt.study import Reporter, StudyConfig, Workspace, make_spec, run_study
from mergekit_dpt.study.merging import Evaluator, Materials, changed_coordinates, merged
from mergekit_dpt.study.results import StudyResult
from mergekit_dpt.study.run import ORDER
from mergekit_dpt.study.stages import finetune_task, joint_reason, pretrain_base
from tests.study.helpers import MICRO


def micro(tmp_path: Path, **changes: object) -> Workspace:
    cfg = StudyConfig.for_mode("quick", **{**MICRO, **changes})
    return Workspace(cfg, make_spec(cfg), tmp_path / "work", Reporter(enabled=False), cache_dir=tmp_path / "cache")


def test_run_study_gives_every_method_and_the_analysis(tmp_path: Path) -> None:
    result = run_study(micro(tmp_path))
    assert [m.name for m in result.methods] == list(ORDER)
    assert all(m.metrics["n_samples"] == 10 for m in result.methods)
    plain, dpt = result.overlap["plain"], result.overlap["dpt"]
    assert [r["k"] for r in plain["results"]] == [1.0, 10.0, 50.0]
    assert all(r["overlap_percent"] == 0.0 for r in dpt["results"])  # disjoint by construction
    assert result.dpt["shares"] == {"plan": 0.5, "pred": 0.5} and result.dpt["mask_evolution"]
    assert StudyResult.from_json(result.to_json()) == result
    again = micro(tmp_path)
    again.reporter = Reporter(enabled=True)
    run_study(again, baselines=False)  # the checkpoints are reused, not retrained
    assert again.reporter.timings["pretrain (joint game loss)"] < 1.0


def test_synthetic_test_set_of_its_own(tmp_path: Path) -> None:
    ws = micro(tmp_path, n_test=30)
    test = ws.test_samples()
    assert len(test) == 30 and len(ws.splits()["test"]) == 10
    assert ws.test_samples() is test
    assert len(micro(tmp_path, n_test=0).test_samples()) == 10


def test_deterministic_by_seed(tmp_path: Path) -> None:
    ws_a, ws_b = micro(tmp_path / "a"), micro(tmp_path / "b")
    base_a = pretrain_base(ws_a, ws_a.work / "base.safetensors")
    base_b = pretrain_base(ws_b, ws_b.work / "base.safetensors")
    plan_a = finetune_task(ws_a, base_a, "plan", ws_a.work / "plan.safetensors")
    plan_b = finetune_task(ws_b, base_b, "plan", ws_b.work / "plan.safetensors")
    ev = Evaluator(base_a, ws_a.evaluate)
    assert ev(_state(plan_a)) == ev(_state(plan_b))


def _state(path: Path) -> dict[str, torch.Tensor]:
    from mergekit_dpt.io import open_checkpoint

    with open_checkpoint(path) as ckpt:
        return {k: ckpt.get_tensor(k) for k in ckpt.keys()}


def test_joint_reasoning_keeps_the_merged_coordinates(tmp_path: Path) -> None:
    ws = micro(tmp_path)
    base = pretrain_base(ws, ws.work / "base.safetensors")
    plain = Materials(base, finetune_task(ws, base, "plan", ws.work / "plan.safetensors"),
                      finetune_task(ws, base, "pred", ws.work / "pred.safetensors"), False)
    ev = Evaluator(base, ws.evaluate)
    state = merged("sparse", plain, k=1.0)
    masks = changed_coordinates(ev.base_state, state)
    kept = sum(int(m.sum()) for m in masks.values())
    total = sum(m.numel() for m in masks.values())
    assert 0 < kept <= 0.02 * total + 2  # two tasks x 1% (ties aside)
    model = joint_reason(ws, ev.model(state), masks)
    after = model.state_dict()
    for name, mask in masks.items():
        assert torch.equal(after[name][mask], state[name][mask])
    assert any(not torch.equal(after[n], state[n]) for n in masks)
