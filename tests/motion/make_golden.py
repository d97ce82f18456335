"""Regenerate the golden fixture of test_golden.py (only after an intended change of the model).

    python -m tests.motion.make_golden      (from the repository root)

Writes data/golden_tiny.safetensors (a seeded micro model with non-zero heads, box2d and pose2d
cues) and data/golden_tiny.json (a fixed input batch and the outputs it must give).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from mergekit_dpt.motion.checkpoint import save_model
from mergekit_dpt.motion.model import MotionConfig
from tests.motion.builders import cue_batch, line_batch, randomised

HERE = Path(__file__).resolve().parent / "data"
CONFIG = MotionConfig(n_embd=16, n_head=2, n_ff=32, n_local=2, n_global=1, n_decoder=1, max_agents=8,
                      cues=("box2d", "pose2d"), n_joints=3)


def golden_batch() -> dict[str, torch.Tensor]:
    batch = cue_batch(line_batch(B=2, A=4, seed=0), n_joints=3, seed=1)
    batch.valid[1, 3] = False  # a padded slot
    batch.traj[1, 3] = 0.0
    batch.cue_valid["pose2d"][0, 1, :, 2] = False  # a missing keypoint
    return {"traj": batch.traj, "valid": batch.valid, "box2d": batch.cues["box2d"], "pose2d": batch.cues["pose2d"],
            "box2d_valid": batch.cue_valid["box2d"], "pose2d_valid": batch.cue_valid["pose2d"]}


def main() -> None:
    from mergekit_dpt.motion.data.samples import MotionBatch

    HERE.mkdir(exist_ok=True)
    model = randomised(CONFIG, seed=0)
    save_model(model, HERE / "golden_tiny.safetensors", note="golden fixture of tests/motion/test_golden.py")
    arrays = golden_batch()
    batch = MotionBatch(arrays["traj"], arrays["valid"], {"box2d": arrays["box2d"], "pose2d": arrays["pose2d"]},
                        {"box2d": arrays["box2d_valid"], "pose2d": arrays["pose2d_valid"]})
    with torch.no_grad():
        out = model(batch)
    record = {k: v.tolist() for k, v in arrays.items()} | {"plan": out.plan.tolist(), "pred": out.pred.tolist()}
    (HERE / "golden_tiny.json").write_text(json.dumps(record) + "\n")


if __name__ == "__main__":
    main()
