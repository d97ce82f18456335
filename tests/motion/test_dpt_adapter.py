"""The motion model's per-task losses drive the DPT trainer adapter unchanged."""

from __future__ import annotations

import functools

import torch

from mergekit_dpt.dpt import DPTTrainer
from mergekit_dpt.motion import MotionLoader, load_samples, parse_data_spec, plan_loss, pred_loss
from mergekit_dpt.motion.model import UnifiedMotionModel, layer_groups, preset


def test_dpt_on_the_tiny_motion_model() -> None:
    torch.manual_seed(0)
    model = UnifiedMotionModel(preset("tiny"))
    frozen = UnifiedMotionModel(preset("tiny")).requires_grad_(False)
    frozen.load_state_dict(model.state_dict())
    train = MotionLoader(load_samples(parse_data_spec("synthetic:100", max_neighbours=4))["train"], 16,
                         shuffle=True, seed=0)
    groups = [f"{name}={rx}" for name, rx in layer_groups(model.config)]
    trainer = DPTTrainer(model, {"plan": functools.partial(plan_loss, frozen=frozen), "pred": pred_loss},
                         allocation={"plan": 0.5, "pred": 0.5}, lr=1e-3, progress=False, groups=groups)
    result = trainer.fit(train, epochs=2)
    assert set(result.materials) == {"plan", "pred"}
    plan_mask, pred_mask = result.masks["plan"], result.masks["pred"]
    assert not any((plan_mask[k] & pred_mask[k]).any() for k in plan_mask)  # disjoint by construction
    assert any(m.any() for m in plan_mask.values()) and any(m.any() for m in pred_mask.values())
    material = UnifiedMotionModel(model.config)
    material.load_state_dict(result.materials["plan"])  # a material is a motion model again
