"""--score motion: merged motion models scored on the base's validation split (relative ADE)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from mergekit_dpt.cli import main
from mergekit_dpt.motion.checkpoint import save_model
from mergekit_dpt.motion.data.spec import parse_data_spec
from mergekit_dpt.motion.model import preset
from mergekit_dpt.motion.scoring import model_scorer
from tests.motion.builders import randomised


def test_k_auto_with_the_motion_score(tmp_path: Path) -> None:
    spec = parse_data_spec("synthetic:120")
    base = randomised(preset("tiny"))
    save_model(base, tmp_path / "base.safetensors", data=spec.to_dict())
    for task, seed in (("plan", 1), ("pred", 2)):
        model = randomised(preset("tiny"))
        gen = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for p in model.parameters():
                p.add_(0.05 * torch.randn(p.shape, generator=gen))
        save_model(model, tmp_path / f"{task}.safetensors", data=spec.to_dict())
    score = model_scorer(tmp_path / "base.safetensors", cache_dir=tmp_path / "cache")
    assert score(base.state_dict()) == pytest.approx(2.0)
    out = tmp_path / "auto.safetensors"
    result = CliRunner().invoke(main, [
        "merge", "--method", "sparse", "--k", "auto", "--score", "motion", "--k-candidates", "1,10,100",
        "--base", str(tmp_path / "base.safetensors"), str(tmp_path / "plan.safetensors"),
        str(tmp_path / "pred.safetensors"), "-o", str(out), "--json", "-q"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    auto = json.loads(result.output)["auto_k"]
    assert set(auto["scores"]) == {"1.0", "10.0", "100.0"}
    assert str(auto["best"]) == min(auto["scores"], key=lambda k: (auto["scores"][k], float(k))) and out.exists()
