from __future__ import annotations

import pytest
import torch

from mergekit_dpt.motion.data.samples import MotionBatch
from mergekit_dpt.motion.metrics import collided, constant_velocity, evaluate
from mergekit_dpt.motion.model import MotionOutput


def scene() -> tuple[MotionBatch, MotionOutput]:
    """Two samples, one neighbour each; ego GT stays at the origin; hand-placed plans and predictions."""
    T = 21
    traj = torch.zeros(2, 2, T, 2)
    traj[0, 1, :, 0] = 0.5  # sample 0: the neighbour stays 0.5 m from the GT plan (a GT "collision")
    traj[1, 1, :, 0] = 3.0  # sample 1: the neighbour stays 3 m away
    valid = torch.ones(2, 2, T, dtype=torch.bool)
    batch = MotionBatch(traj, valid)
    plan = torch.zeros(2, 12, 2)
    plan[0, :, 1] = 1.0  # sample 0: 1 m off sideways at every step: ADE = FDE = 1, a miss
    plan[1, -1, 0] = 0.4  # sample 1: only the final step is 0.4 m off: ADE 0.4/12, FDE 0.4, no miss
    plan[1, 5, 0] = 2.5  # ... and step 5 comes within 0.5 m of the neighbour: a collision
    pred = traj[:, 1:, 9:].clone()
    pred[0, 0, :, 0] += 1.0  # 1 m error at every step of sample 0's neighbour
    return batch, MotionOutput(plan, pred)


def test_the_six_metrics_by_hand() -> None:
    batch, out = scene()
    m = evaluate(lambda b: out, [batch])
    assert m.plan_ade == pytest.approx((1.0 + (0.4 + 2.5) / 12) / 2)
    assert m.plan_fde == pytest.approx((1.0 + 0.4) / 2)
    assert m.miss_rate == pytest.approx(0.5)
    # sample 0: plan (0, 1) vs neighbour (0.5, 0): 1.118 m, no collision; sample 1: step 5 at 0.5 m
    assert m.collision_rate == pytest.approx(0.5)
    assert m.gt_collision_rate == pytest.approx(0.5)  # sample 0's GT plan is 0.5 m from its neighbour
    assert m.pred_ade == pytest.approx(0.5)  # 24 neighbour steps: 12 with 1 m error, 12 exact
    assert m.pred_fde == pytest.approx(0.5)
    assert m.n_samples == 2 and m.n_neighbour_steps == 24


def test_invalid_neighbour_steps_are_ignored() -> None:
    batch, out = scene()
    batch.valid[1, 1, 9 + 5] = False  # the colliding step of sample 1 has no ground truth
    batch.valid[0, 1, 9:15] = False  # half of sample 0's neighbour future is missing
    m = evaluate(lambda b: out, [batch])
    assert m.collision_rate == pytest.approx(0.0)
    assert m.n_neighbour_steps == 24 - 1 - 6
    assert m.pred_ade == pytest.approx(6.0 / 17)
    assert m.pred_fde == pytest.approx(0.5)


def test_collided_threshold_is_strict() -> None:
    plan = torch.zeros(1, 1, 2)
    others = torch.tensor([[[[0.6, 0.0]]]])
    assert not collided(plan, others, torch.ones(1, 1, 1, dtype=torch.bool)).item()
    assert collided(plan, others * 0.99, torch.ones(1, 1, 1, dtype=torch.bool)).item()


def test_constant_velocity_extrapolates_the_last_step() -> None:
    T = 21
    t = torch.arange(T, dtype=torch.float32)
    traj = torch.stack([0.4 * (t - 8), 0.1 * (t - 8)], -1)[None, None].repeat(1, 2, 1, 1)  # straight lines
    traj[0, 1] += 1.0
    valid = torch.ones(1, 2, T, dtype=torch.bool)
    batch = MotionBatch(traj, valid)
    m = evaluate(constant_velocity, [batch])
    assert m.plan_ade == pytest.approx(0.0, abs=1e-6) and m.pred_ade == pytest.approx(0.0, abs=1e-6)
    valid[0, 1, 7] = False  # no velocity without the step before the last: stays put
    out = constant_velocity(MotionBatch(traj, valid))
    assert (out.pred[0, 0] == traj[0, 1, 8]).all()
