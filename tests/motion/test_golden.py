"""The outputs of a tiny seeded checkpoint on a fixed batch must not change (regenerate with
``python -m tests.motion.make_golden`` only after an intended change of the model)."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from mergekit_dpt.motion import load_model
from mergekit_dpt.motion.data.samples import MotionBatch

DATA = Path(__file__).resolve().parent / "data"


def test_golden_outputs() -> None:
    record = json.loads((DATA / "golden_tiny.json").read_text())
    t = {k: torch.tensor(v) for k, v in record.items()}
    batch = MotionBatch(t["traj"], t["valid"], {"box2d": t["box2d"], "pose2d": t["pose2d"]},
                        {"box2d": t["box2d_valid"], "pose2d": t["pose2d_valid"]})
    model = load_model(DATA / "golden_tiny.safetensors")
    with torch.no_grad():
        out = model(batch)
    torch.testing.assert_close(out.plan, t["plan"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out.pred, t["pred"], atol=1e-5, rtol=1e-5)
    assert (out.pred[1, 2] == 0).all()  # the padded slot
    assert not torch.allclose(out.plan, torch.zeros_like(out.plan))
