"""``dptmerge motion dpt``: materials with disjoint encoder masks that load and analyse as motion models."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from click.testing import CliRunner

from mergekit_dpt.analysis import analyze
from mergekit_dpt.cli import main
from mergekit_dpt.dpt import load_mask_file
from mergekit_dpt.errors import ParameterError
from mergekit_dpt.motion.checkpoint import load_model, save_model
from mergekit_dpt.motion.data.spec import parse_data_spec
from mergekit_dpt.motion.dpt_stage import parse_growth, parse_ratio
from mergekit_dpt.motion.model import preset
from tests.motion.builders import randomised


def test_ratio_parsing() -> None:
    assert parse_ratio("50:50") == {"plan": 0.5, "pred": 0.5}
    assert parse_ratio("90:10") == {"plan": 0.9, "pred": 0.1}
    assert parse_ratio("auto") == "auto"
    assert parse_growth("1:3") == 0.25 and parse_growth("3:1") == 0.75
    for bad in ("50", "a:b", "0:1"):
        try:
            parse_ratio(bad)
        except ParameterError:
            continue
        raise AssertionError(bad)


def test_motion_dpt_command(tmp_path: Path) -> None:
    spec = parse_data_spec("synthetic:160")
    save_model(randomised(preset("tiny")), tmp_path / "base.safetensors", data=spec.to_dict())
    out = tmp_path / "materials"
    result = CliRunner().invoke(main, ["motion", "dpt", "--base", str(tmp_path / "base.safetensors"), "-o", str(out),
                                       "--allocation", "60:40", "--epochs", "2", "--batch-size", "32",
                                       "--cache-dir", str(tmp_path / "cache"), "--json"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    assert summary["mask_sizes"]["plan"] == int(summary["scope_size"] * 0.6)
    plan_mask = load_mask_file(out / "plan.mask.safetensors")
    pred_mask = load_mask_file(out / "pred.mask.safetensors")
    shared = [k for k in plan_mask if k.startswith(("embed.", "local_former.", "global_former."))]
    assert shared and not any(bool((plan_mask[k] & pred_mask[k]).any()) for k in shared if k in pred_mask)
    plan = load_model(out / "plan.safetensors")  # materials are motion checkpoints
    base = load_model(tmp_path / "base.safetensors")
    untouched = ~plan_mask["global_former.layers.0.attn.c_attn.weight"]
    assert torch.equal(plan.state_dict()["global_former.layers.0.attn.c_attn.weight"][untouched],
                       base.state_dict()["global_former.layers.0.attn.c_attn.weight"][untouched])
    report = analyze(out / "base.safetensors", [out / "plan.safetensors", out / "pred.safetensors"],
                     k=(1, 10, 25, 50), include=r"^(embed|local_former|global_former)\.")
    assert [r.overlap_percent for r in report.results] == [0.0, 0.0, 0.0, 0.0]
    assert report.group_source == "metadata" and "L0" in report.group_order


def test_dpt_selection_keeps_each_materials_best_validation_epoch(tmp_path: Path) -> None:
    from mergekit_dpt.motion.data.samples import MotionLoader
    from mergekit_dpt.motion.data.spec import load_splits
    from mergekit_dpt.motion.dpt_stage import dpt_materials
    from mergekit_dpt.motion.metrics import evaluate
    from mergekit_dpt.motion.train import val_score

    spec = parse_data_spec("synthetic:160", max_neighbours=4)
    save_model(randomised(preset("tiny")), tmp_path / "base.safetensors", data=spec.to_dict())
    common = {"epochs": 2, "batch_size": 32, "lr": {"plan": 3e-3, "pred": 3e-3}, "progress": False,
              "cache_dir": tmp_path / "cache"}
    picked = dpt_materials(tmp_path / "base.safetensors", tmp_path / "sel", spec, select=True, **common)
    last = dpt_materials(tmp_path / "base.safetensors", tmp_path / "last", spec, **common)
    assert set(picked.kept_epoch) == {"plan", "pred"} and not last.kept_epoch
    val = MotionLoader(load_splits(spec, tmp_path / "cache")["val"], 256)
    base = load_model(tmp_path / "base.safetensors")
    for task, epoch in picked.kept_epoch.items():
        score = val_score(task)
        chosen = load_model(tmp_path / "sel" / f"{task}.safetensors")
        s_chosen, s_base = score(evaluate(chosen, val)), score(evaluate(base, val))
        s_last = score(evaluate(load_model(tmp_path / "last" / f"{task}.safetensors"), val))
        assert s_chosen <= s_base and s_chosen <= s_last  # never worse than the start or the last epoch
        if epoch == 0:
            assert all(torch.equal(v, base.state_dict()[k]) for k, v in chosen.state_dict().items())
        elif epoch == 2:
            assert s_chosen == s_last
