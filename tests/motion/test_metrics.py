from __future__ import annotations

import json
import math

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


def missing_steps_scene() -> tuple[MotionBatch, MotionOutput]:
    """Sample 0: the ego walks +x at 0.4 m per step, its ground truth missing at future steps 2 and 11 (the last;
    stored as (0, 0), the convention for a missing step); the plan follows the truth but is 1 m off sideways at
    step 0. A neighbour stands at (0, -0.3), seen only at future step 2. Sample 1: the plan is exact but 0.7 m
    off at the final step; its neighbour has no future."""
    T = 21
    t = torch.arange(T, dtype=torch.float32)
    traj = torch.zeros(2, 2, T, 2)
    traj[:, 0, :, 0] = 0.4 * (t - 8)
    traj[:, 1, :, 1] = -0.3
    valid = torch.ones(2, 2, T, dtype=torch.bool)
    valid[0, 0, 9 + 2] = valid[0, 0, 9 + 11] = False
    traj[0, 0, 9 + 2] = traj[0, 0, 9 + 11] = 0.0
    valid[0, 1, 9:] = False
    valid[0, 1, 9 + 2] = True
    valid[1, 1, 9:] = False
    plan = (0.4 * torch.arange(1, 13, dtype=torch.float32))[None, :, None] * torch.tensor([1.0, 0.0])
    plan = plan.repeat(2, 1, 1)  # (2, 12, 2): the true line
    plan[0, 0, 1] = 1.0
    plan[1, -1, 0] += 0.7
    pred = traj[:, 1:, 9:].clone()
    return MotionBatch(traj, valid), MotionOutput(plan, pred)


def test_missing_ego_steps_are_never_scored() -> None:
    batch, out = missing_steps_scene()
    m = evaluate(lambda b: out, [batch])
    # sample 0: 1 m error on 1 of its 10 valid steps; sample 1: 0.7 m on 1 of 12
    assert m.plan_ade == pytest.approx((1.0 / 10 + 0.7 / 12) / 2)
    assert m.plan_fde == pytest.approx(0.7)  # sample 0 has no final step: left out of FDE and miss rate
    assert m.miss_rate == pytest.approx(1.0)
    # the ground-truth ego at the missing step 2 would be (0, 0), 0.3 m from the neighbour: not a collision
    assert m.gt_collision_rate == 0.0 and m.collision_rate == 0.0
    assert m.pred_ade == pytest.approx(0.0) and m.n_neighbour_steps == 1
    assert (m.n_samples, m.n_missing_plan_steps, m.n_no_plan_future, m.n_no_plan_final) == (2, 2, 0, 1)


def test_constant_velocity_is_not_compared_with_the_origin_at_missing_steps() -> None:
    batch, _ = missing_steps_scene()
    m = evaluate(constant_velocity, [batch])
    assert m.plan_ade == pytest.approx(0.0, abs=1e-6) and m.plan_fde == pytest.approx(0.0, abs=1e-6)


def test_a_sample_without_ego_future_is_left_out_and_nothing_is_nan_in_json() -> None:
    batch, out = missing_steps_scene()
    batch.valid[1, 0, 9:] = False  # sample 1: no ego ground truth at all
    m = evaluate(lambda b: out, [batch])
    assert m.plan_ade == pytest.approx(1.0 / 10)  # sample 0 only
    assert m.n_no_plan_future == 1 and m.n_no_plan_final == 2
    assert math.isnan(m.plan_fde) and math.isnan(m.miss_rate)  # nothing to score: NaN, not 0
    as_json = m.to_json()
    assert as_json["plan_fde"] is None and as_json["miss_rate"] is None and as_json["plan_ade"] == m.plan_ade
    json.dumps(as_json, allow_nan=False)
