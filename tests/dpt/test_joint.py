"""Joint reasoning trains only the coordinates no mask covers; covered ones stay bit-identical."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mergekit_dpt.dpt import DPTTrainer, joint_reasoning, load_mask_file
from mergekit_dpt.errors import KeyMismatchError, ParameterError, ShapeMismatchError
from tests.dpt.dpthelpers import TASKS2, TinyNet, bits_equal, loss_a, loss_b, make_batches


def joint(model: torch.nn.Module, batch: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    return loss_a(model, batch) + loss_b(model, batch)


@pytest.mark.parametrize("source", ["result", "files"])
def test_covered_coordinates_stay_bit_identical(tmp_path: Path, source: str) -> None:
    model = TinyNet()
    result = DPTTrainer(model, TASKS2, scope=r"^trunk\.", allocation={"a": 0.3, "b": 0.3},
                        progress=False).fit(make_batches(), epochs=2)
    if source == "result":
        masks: object = result.masks
        given = list(result.masks.values())
    else:  # mask files: the scope masks plus each task's own head
        masks = [result.save(tmp_path)[f"{t}.mask"] for t in result.tasks]
        given = [load_mask_file(p) for p in masks]  # type: ignore[union-attr]
    before = {k: v.clone() for k, v in model.state_dict().items()}
    out = joint_reasoning(model, masks, joint, make_batches(), epochs=3, lr=1e-2,  # type: ignore[arg-type]
                          optimizer=lambda ps, t: torch.optim.AdamW(ps, lr=1e-2, weight_decay=0.5))
    trained = out.state_dict()
    covered_total = changed = 0
    for name, value in before.items():
        none = torch.zeros_like(value, dtype=torch.bool)
        covered = given[0].get(name, none) | given[1].get(name, none)
        covered_total += int(covered.sum())
        assert bits_equal(trained[name][covered], value[covered]), name
        changed += int((trained[name][~covered] != value[~covered]).sum())
    assert changed > 0 and out.covered == covered_total
    assert all(bits_equal(model.state_dict()[k], v) for k, v in before.items())  # input untouched
    assert len(out.losses) == 12 and out.losses[-1] < out.losses[0]


def test_scope_freezes_the_rest_and_names_are_checked() -> None:
    model = TinyNet()
    mask = {"trunk.0.weight": torch.ones_like(model.trunk[0].weight, dtype=torch.bool)}
    out = joint_reasoning(model, [mask], joint, make_batches(), scope=r"^trunk\.", lr=1e-2)
    state = out.state_dict()
    assert bits_equal(state["trunk.0.weight"], model.trunk[0].weight.detach())
    assert bits_equal(state["head_a.weight"], model.head_a.weight.detach())
    assert not torch.equal(state["trunk.3.weight"], model.trunk[3].weight.detach())
    with pytest.raises(KeyMismatchError, match="not parameters"):
        joint_reasoning(model, [{"nope": torch.ones(1, dtype=torch.bool)}], joint, make_batches())
    with pytest.raises(ShapeMismatchError, match="shape"):
        joint_reasoning(model, [{"trunk.0.weight": torch.ones(2, dtype=torch.bool)}], joint, make_batches())
    full = {n: torch.ones_like(p, dtype=torch.bool) for n, p in model.named_parameters()}
    with pytest.raises(ParameterError, match="nothing to train"):
        joint_reasoning(model, [full], joint, make_batches())
