"""Evaluation metrics of planning and prediction, and the constant-velocity baseline.

* plan ADE / FDE: the ego's mean / final L2 error (m);
* collision rate: share of samples whose plan comes within 0.6 m of any valid neighbour's
  ground-truth future at the same step; ``gt_collision_rate`` is the ground-truth plan's own rate on
  the same samples (high on ETH/UCY, where people walk side by side);
* miss rate: share of samples whose final ego error exceeds 0.5 m;
* prediction ADE / FDE: over every valid neighbour future step / every valid neighbour final step.
"""

from __future__ import annotations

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
    n_samples: int
    n_neighbour_steps: int

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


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


class _Sums:
    def __init__(self) -> None:
        self.v: dict[str, float] = dict.fromkeys(
            ("n", "ade", "fde", "col", "gt_col", "miss", "p_err", "p_steps", "p_fde", "p_final"), 0.0
        )

    def add(self, out: MotionOutput, batch: MotionBatch, obs_len: int) -> None:
        plan_gt, pred_gt, valid = batch.future(obs_len)
        err = torch.linalg.vector_norm(out.plan - plan_gt, dim=-1)  # (B, F)
        p_err = torch.linalg.vector_norm(out.pred - pred_gt, dim=-1) * valid  # (B, N, F)
        v = self.v
        v["n"] += len(batch)
        v["ade"] += err.mean(dim=1).sum().item()
        v["fde"] += err[:, -1].sum().item()
        v["miss"] += (err[:, -1] > MISS_THRESHOLD).sum().item()
        v["col"] += collided(out.plan, pred_gt, valid).sum().item()
        v["gt_col"] += collided(plan_gt, pred_gt, valid).sum().item()
        v["p_err"] += p_err.sum().item()
        v["p_steps"] += valid.sum().item()
        v["p_fde"] += p_err[:, :, -1].sum().item()
        v["p_final"] += valid[:, :, -1].sum().item()

    def result(self) -> MotionMetrics:
        v = self.v
        n, steps, final = max(v["n"], 1.0), max(v["p_steps"], 1.0), max(v["p_final"], 1.0)
        return MotionMetrics(
            plan_ade=v["ade"] / n,
            plan_fde=v["fde"] / n,
            collision_rate=v["col"] / n,
            gt_collision_rate=v["gt_col"] / n,
            miss_rate=v["miss"] / n,
            pred_ade=v["p_err"] / steps,
            pred_fde=v["p_fde"] / final,
            n_samples=int(v["n"]),
            n_neighbour_steps=int(v["p_steps"]),
        )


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
