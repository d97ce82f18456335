from __future__ import annotations

import pytest
import torch
from torch import Tensor, nn

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.motion.data.samples import MotionBatch
from mergekit_dpt.motion.losses import (
    GameLoss,
    ade,
    collision_cost,
    collision_penalty,
    forecaster_step_loss,
    plan_loss,
    planner_step_loss,
    pred_loss,
    regret,
)
from mergekit_dpt.motion.model import MotionOutput
from tests.motion.builders import line_batch


def test_phi_in_its_three_regimes() -> None:
    d = torch.tensor([0.0, 0.3, 0.6, 0.7, 0.8, 1.5])
    # inside tau: -(d - 0.6) + 0.1; buffer: (d - 0.8)^2 / 0.4; beyond tau + eps: 0
    expected = torch.tensor([0.7, 0.4, 0.1, 0.025, 0.0, 0.0])
    torch.testing.assert_close(collision_penalty(d, tau=0.6, eps=0.2), expected)
    below, above = collision_penalty(torch.tensor([0.6 - 1e-6, 0.6 + 1e-6]))
    assert abs(float(below - above)) < 1e-5  # continuous at tau


def test_collision_cost_is_the_worst_neighbours_sum_over_valid_steps() -> None:
    plan = torch.zeros(1, 3, 2)  # the ego stands at the origin for 3 steps
    others = torch.tensor([[[[0.3, 0.0], [0.7, 0.0], [2.0, 0.0]],  # phi: 0.4 + 0.025 + 0 = 0.425
                            [[0.6, 0.0], [0.6, 0.0], [0.0, 0.3]]]])  # phi: 0.1 + 0.1 + 0.4 = 0.6
    torch.testing.assert_close(collision_cost(plan, others), torch.tensor([0.6]))
    valid = torch.tensor([[[True, True, True], [True, True, False]]])  # drops the 0.4 of neighbour 1
    torch.testing.assert_close(collision_cost(plan, others, valid), torch.tensor([0.425]))
    assert collision_cost(plan, others[:, :0]).tolist() == [0.0]  # no neighbour


def test_regret_and_ade_by_hand() -> None:
    others = torch.tensor([[[[0.0, 0.0], [0.0, 0.0]]]])  # one neighbour at the origin
    plan = torch.tensor([[[0.3, 0.0], [0.3, 0.0]]])  # phi 0.4 twice: C = 0.8
    ref = torch.tensor([[[1.0, 0.0], [1.0, 0.0]]])  # C = 0
    torch.testing.assert_close(regret(plan, ref, others), torch.tensor([0.8]))
    torch.testing.assert_close(ade(plan, ref), torch.tensor(0.7))
    valid = torch.tensor([[True, False]])
    torch.testing.assert_close(ade(torch.tensor([[[3.0, 4.0], [0.0, 9.0]]]), torch.zeros(1, 2, 2), valid),
                               torch.tensor(5.0))


class Fixed(nn.Module):
    """A stand-in model whose plan and predictions are free parameters (one sample, one neighbour)."""

    def __init__(self, plan: Tensor, pred: Tensor) -> None:
        super().__init__()
        self.plan, self.pred = nn.Parameter(plan), nn.Parameter(pred)

    def forward(self, batch: MotionBatch) -> MotionOutput:
        return MotionOutput(self.plan, self.pred)


def toy() -> tuple[MotionBatch, Fixed]:
    """GT: the ego stays at the origin, the neighbour stays 2 m away; the model plans 0.3 m from
    the predicted neighbour, which it predicts at (0.5, 0)."""
    T = 21
    traj = torch.zeros(1, 2, T, 2)
    traj[0, 1, :, 0] = 2.0
    batch = MotionBatch(traj, torch.ones(1, 2, T, dtype=torch.bool))
    plan = torch.zeros(1, 12, 2)
    plan[..., 0] = 0.2  # 0.3 m from the predicted neighbour: phi 0.4 per step
    pred = torch.zeros(1, 1, 12, 2)
    pred[..., 0] = 0.5  # 0.5 m from the GT plan: phi 0.2 per step
    return batch, Fixed(plan, pred)


def test_planner_step_penalises_regret_and_keeps_predictions_detached() -> None:
    batch, model = toy()
    loss = planner_step_loss(model, batch)
    # ADE 0.2 + 0.1 * (C(plan, pred) = 12 * 0.4 - C(gt, pred) = 12 * 0.2)
    torch.testing.assert_close(loss, torch.tensor(0.2 + 0.1 * (4.8 - 2.4)))
    loss.backward()
    assert model.pred.grad is None
    flipped = planner_step_loss(model, batch, GameLoss(planner_sign=-1.0))
    torch.testing.assert_close(flipped, torch.tensor(0.2 - 0.1 * 2.4))


def test_forecaster_terms() -> None:
    batch, model = toy()
    ade_pred = 1.5  # predicted 0.5, true 2.0
    # paper (as printed): ADE + lam * (C(gt plan, gt pred) = 0 - C(gt plan, pred) = 2.4)
    loss = forecaster_step_loss(model, batch)
    torch.testing.assert_close(loss, torch.tensor(ade_pred - 0.1 * 2.4))
    loss.backward()
    assert model.plan.grad is None and model.pred.grad is not None
    regret_value = 4.8 - 2.4
    for term, expected in [("adversarial", ade_pred - 0.1 * regret_value),
                           ("cooperative", ade_pred + 0.1 * regret_value), ("none", ade_pred)]:
        torch.testing.assert_close(forecaster_step_loss(model, batch, GameLoss(forecaster_term=term)),
                                   torch.tensor(expected))
    weaker = GameLoss(forecaster_lam=0.01)  # the forecaster's own weight; the planner keeps lam
    torch.testing.assert_close(forecaster_step_loss(model, batch, weaker), torch.tensor(ade_pred - 0.01 * 2.4))
    torch.testing.assert_close(planner_step_loss(model, batch, weaker), torch.tensor(0.2 + 0.1 * 2.4))


def test_fine_tuning_losses() -> None:
    batch, model = toy()
    torch.testing.assert_close(pred_loss(model, batch), torch.tensor(1.5))
    torch.testing.assert_close(plan_loss(model, batch), torch.tensor(0.2 + 0.1 * 2.4))
    _, frozen = toy()
    with torch.no_grad():
        frozen.pred.fill_(5.0)  # frozen predictions far away: no collision term
    loss = plan_loss(model, batch, frozen=frozen)
    torch.testing.assert_close(loss, torch.tensor(0.2))
    loss.backward()
    assert frozen.pred.grad is None and model.pred.grad is None


def test_game_loss_validation() -> None:
    with pytest.raises(ParameterError, match="forecaster_term"):
        GameLoss(forecaster_term="friendly")
    with pytest.raises(ParameterError, match="planner_sign"):
        GameLoss(planner_sign=0.5)


def test_losses_drive_the_real_model(tiny: nn.Module) -> None:
    batch = line_batch(B=2, A=3)
    tiny.train()
    for fn in (planner_step_loss, forecaster_step_loss, plan_loss, pred_loss):
        tiny.zero_grad()
        loss = fn(tiny, batch)
        assert loss.dim() == 0 and torch.isfinite(loss)
        loss.backward()
    planner = {n for n, p in tiny.named_parameters() if p.grad is not None}
    assert any(n.startswith("pred_decoder.") for n in planner)  # pred_loss trained the prediction decoder
