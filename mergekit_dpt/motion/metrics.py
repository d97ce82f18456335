"""Evaluation metrics of planning and prediction, and the constant-velocity baseline.

Only steps with ground truth are scored; a missing step is never compared with anything.

* plan ADE: per sample, the mean L2 error of the ego over its valid future steps, averaged over the
  samples with at least one (a sample whose ego future is all missing is left out);
* plan FDE / miss rate: the L2 error at the final future step / the share of samples where it exceeds
  0.5 m, over the samples whose final ego step is valid (the others are left out: an FDE is always
  the error at the full horizon);
* collision rate: share of the ADE samples whose plan comes within 0.6 m of a neighbour's
  ground-truth future at a step where both the ego's and that neighbour's ground truth are valid;
  ``gt_collision_rate`` is the ground-truth plan's own rate on the same samples and steps (high on
  ETH/UCY, where people walk side by side);
* prediction ADE / FDE: over every valid neighbour future step / every valid neighbour final step.

The ``n_*`` fields count what was scored and what was left out. A metric with nothing to score is NaN
(the CLI prints ``n/a``), never a silent 0.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

from mergekit_dpt.motion.data.samples import OBS_LEN, MotionBatch
from mergekit_dpt.motion.model import MotionOutput

COLLISION_THRESHOLD, MISS_THRESHOLD = 0.6, 0.5


@dataclass(frozen=True)
class MotionMetrics:
    plan_ade: float
    plan_fde: float
    collision_rate: float
    gt_collision_rate: float
    miss_rate: float
    pred_ade: float
    pred_fde: float
    n_samples: int  # samples evaluated
    n_neighbour_steps: int  # valid neighbour future steps scored by pred ADE
    n_missing_plan_steps: int = 0  # ego future steps without ground truth (never scored)
    n_no_plan_future: int = 0  # samples without any valid ego future step: left out of ADE and collisions
    n_no_plan_final: int = 0  # samples whose final ego step is missing: left out of FDE and miss rate

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)

    def to_json(self) -> dict[str, float | int | None]:
        """:meth:`to_dict` with every metric that had nothing to score (NaN) as None (JSON null)."""
        return {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in asdict(self).items()}


def constant_velocity(batch: MotionBatch, fut_len: int = 12, obs_len: int = OBS_LEN) -> MotionOutput:
    """Every agent keeps the velocity of its last observed step (zero if the step before is missing)."""
    last = batch.traj[:, :, obs_len - 1]  # (B, A, 2)
    seen = batch.valid[:, :, obs_len - 2 : obs_len].all(dim=-1, keepdim=True)  # (B, A, 1)
    vel = (last - batch.traj[:, :, obs_len - 2]) * seen  # (B, A, 2)
    steps = torch.arange(1, fut_len + 1, dtype=last.dtype, device=last.device)
    fut = last[:, :, None] + vel[:, :, None] * steps[:, None]  # (B, A, F, 2)
    fut = fut * batch.agent_ok[:, :, None, None]
    return MotionOutput(fut[:, 0], fut[:, 1:])


def collided(
    plan: Tensor, others: Tensor, valid: Tensor, threshold: float = COLLISION_THRESHOLD
) -> Tensor:
    """(B,) bool: the plan (B, F, 2) is within ``threshold`` of a valid neighbour (B, N, F, 2) at some step."""
    d = torch.linalg.vector_norm(plan[:, None] - others, dim=-1)  # (B, N, F)
    return ((d < threshold) & valid).flatten(1).any(dim=1)


def plan_errors(plan: Tensor, plan_gt: Tensor, plan_valid: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Per sample (B,): ADE over the valid steps (0 where none), FDE at the final step, and which samples
    have any valid step. ``plan``, ``plan_gt`` (B, F, 2); ``plan_valid`` (B, F) bool."""
    err = torch.linalg.vector_norm(plan - plan_gt, dim=-1) * plan_valid  # (B, F), 0 where missing
    steps = plan_valid.sum(dim=1)  # (B,)
    ade = err.sum(dim=1) / steps.clamp(min=1)
    return ade, err[:, -1], steps > 0


class _Sums:
    KEYS = ("n", "ade", "ade_n", "fde", "fde_n", "col", "gt_col", "miss", "missing_steps", "p_err", "p_steps",
            "p_fde", "p_final")

    def __init__(self) -> None:
        self.v: dict[str, float] = dict.fromkeys(self.KEYS, 0.0)

    def add(self, out: MotionOutput, batch: MotionBatch, obs_len: int) -> None:
        plan_gt, pred_gt, valid = batch.future(obs_len)
        ego_valid = batch.valid[:, 0, obs_len:]  # (B, F)
        ade, fde, scored = plan_errors(out.plan, plan_gt, ego_valid)
        final = ego_valid[:, -1]  # (B,)
        both = valid & ego_valid[:, None]  # (B, N, F): neighbour and ego ground truth at the step
        p_err = torch.linalg.vector_norm(out.pred - pred_gt, dim=-1) * valid  # (B, N, F)
        v = self.v
        v["n"] += len(batch)
        v["missing_steps"] += (~ego_valid).sum().item()
        v["ade"] += ade[scored].sum().item()
        v["ade_n"] += scored.sum().item()
        v["fde"] += fde[final].sum().item()
        v["fde_n"] += final.sum().item()
        v["miss"] += (fde[final] > MISS_THRESHOLD).sum().item()
        v["col"] += (collided(out.plan, pred_gt, both) & scored).sum().item()
        v["gt_col"] += (collided(plan_gt, pred_gt, both) & scored).sum().item()
        v["p_err"] += p_err.sum().item()
        v["p_steps"] += valid.sum().item()
        v["p_fde"] += p_err[:, :, -1].sum().item()
        v["p_final"] += valid[:, :, -1].sum().item()

    def result(self) -> MotionMetrics:
        v = self.v
        return MotionMetrics(
            plan_ade=_ratio(v["ade"], v["ade_n"]),
            plan_fde=_ratio(v["fde"], v["fde_n"]),
            collision_rate=_ratio(v["col"], v["ade_n"]),
            gt_collision_rate=_ratio(v["gt_col"], v["ade_n"]),
            miss_rate=_ratio(v["miss"], v["fde_n"]),
            pred_ade=_ratio(v["p_err"], v["p_steps"]),
            pred_fde=_ratio(v["p_fde"], v["p_final"]),
            n_samples=int(v["n"]),
            n_neighbour_steps=int(v["p_steps"]),
            n_missing_plan_steps=int(v["missing_steps"]),
            n_no_plan_future=int(v["n"] - v["ade_n"]),
            n_no_plan_final=int(v["n"] - v["fde_n"]),
        )


def _ratio(total: float, count: float) -> float:
    """``total / count``, NaN when nothing was counted."""
    return total / count if count else math.nan


@torch.no_grad()
def evaluate(
    predictor: nn.Module | Callable[[MotionBatch], MotionOutput], batches: Iterable[MotionBatch]
) -> MotionMetrics:
    """The metrics of a model (run in eval mode, its mode restored after) or of ``constant_velocity``."""
    was_training = isinstance(predictor, nn.Module) and predictor.training
    if isinstance(predictor, nn.Module):
        predictor.eval()
    cfg = getattr(predictor, "config", None)
    obs_len = int(getattr(cfg, "obs_len", OBS_LEN))
    sums = _Sums()
    try:
        for batch in batches:
            sums.add(predictor(batch), batch, obs_len)
    finally:
        if was_training and isinstance(predictor, nn.Module):
            predictor.train()
    return sums.result()
