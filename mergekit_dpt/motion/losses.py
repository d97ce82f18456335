"""Losses of the unified model: ADE, the collision cost C, the regret, and the per-task losses.

Collision penalty (DPT supplement; Kedia et al. 2023 use the same with tau = 0.6 m, eps = 0.2 m):
``phi(d) = -(d - tau) + eps/2`` if ``d < tau``; ``(d - tau - eps)^2 / (2 eps)`` if ``tau <= d < tau + eps``;
``0`` beyond (continuous at tau). ``C(plan, others) = max_n sum_t phi(||plan_t - others_{n,t}||)`` per
sample, over valid neighbour steps only; losses take its batch mean.

``regret(plan, ref, others) = C(plan, others) - C(ref, others)``, implemented once. Signs, explicit:

* planner (joint pretraining and plan fine-tuning): ``ADE_ego + planner_sign * lambda * regret(plan_hat,
  plan_gt, pred_hat)`` with ``planner_sign = +1``: plans costlier than the ground-truth plan against the
  predicted neighbours are penalised. The paper prints the other sign (``-1``), which would reward the
  planner for moving towards neighbours; see dpt-paper.md.
* forecaster (joint pretraining), ``forecaster_term``:
  ``"paper"`` (default, adversarial, as printed): ``ADE_neigh + lambda * (C(plan_gt, pred_gt) - C(plan_gt,
  pred_hat))``, rewarding forecasts that make the ground-truth plan costlier (conservative forecasts);
  ``"adversarial"``: ``ADE_neigh - lambda * regret(plan_hat, plan_gt, pred_hat)`` (maximise the planner's
  regret, the project page's wording); ``"cooperative"``: ``+ lambda * regret`` (Kedia et al.'s code);
  ``"none"``: pure ADE.

Each player differentiates only through its own output: the other player's output is detached.

Scale caveat (measured on ETH/UCY): with ADE in metres, C summed over 12 steps and lambda = 0.1, the
adversarial forecaster terms dominate the forecaster's ADE for the costliest neighbour (about 6x the
ADE gradient per step), and joint pretraining then predicts worse than constant velocity. Use
``forecaster_lam`` (e.g. 0.01) or ``forecaster_term="none"`` there; Social-Transmotion's own loss
multiplies ADE by 100, which would make lambda = 0.1 negligible.
``C(plan_gt, pred_hat)`` has no gradient w.r.t. the planning decoder but does reach the shared encoder
through ``pred_hat``. Every loss here has the shape ``loss(model, batch) -> scalar tensor``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.motion.data.samples import OBS_LEN, MotionBatch

TAU, EPS, LAMBDA_COL = 0.6, 0.2, 0.1
FORECASTER_TERMS = ("paper", "adversarial", "cooperative", "none")


def ade(pred: Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
    """Mean L2 error over the (valid) steps; ``pred``, ``target`` (..., F, 2), ``valid`` (..., F)."""
    err = torch.linalg.vector_norm(pred - target, dim=-1)  # (..., F)
    if valid is None:
        return err.mean()
    w = valid.to(err.dtype)
    return (err * w).sum() / w.sum().clamp(min=1.0)


def collision_penalty(d: Tensor, tau: float = TAU, eps: float = EPS) -> Tensor:
    """phi(d): linear inside tau, quadratic in [tau, tau + eps), zero beyond."""
    inside = -(d - tau) + eps / 2
    buffer = (d - tau - eps) ** 2 / (2 * eps)
    return torch.where(d < tau, inside, torch.where(d < tau + eps, buffer, torch.zeros_like(d)))


def collision_cost(
    plan: Tensor, others: Tensor, valid: Tensor | None = None, tau: float = TAU, eps: float = EPS
) -> Tensor:
    """C per sample (B,): the worst neighbour's summed penalty. plan (B, F, 2), others (B, N, F, 2)."""
    d = torch.linalg.vector_norm(plan[:, None] - others, dim=-1)  # (B, N, F)
    phi = collision_penalty(d, tau, eps)
    if valid is not None:
        phi = phi * valid.to(phi.dtype)
    per_neighbour = phi.sum(dim=-1)  # (B, N)
    if per_neighbour.shape[1] == 0:
        return per_neighbour.new_zeros(per_neighbour.shape[0])
    return per_neighbour.max(dim=1).values


def regret(
    plan: Tensor, ref_plan: Tensor, others: Tensor, valid: Tensor | None = None, tau: float = TAU, eps: float = EPS
) -> Tensor:
    """C(plan, others) - C(ref_plan, others) per sample (B,)."""
    return collision_cost(plan, others, valid, tau, eps) - collision_cost(ref_plan, others, valid, tau, eps)


@dataclass(frozen=True)
class GameLoss:
    """The joint (game-theoretic) pretraining objective; see the module docstring for the signs."""

    lam: float = LAMBDA_COL  # lambda_col, weight of the collision terms
    tau: float = TAU  # safe distance (m)
    eps: float = EPS  # buffer (m)
    planner_sign: float = 1.0  # +1: penalise regret (intended); -1: the paper's printed sign
    forecaster_term: str = "paper"  # one of FORECASTER_TERMS
    forecaster_lam: float | None = None  # the forecaster term's weight (None: lam)

    def __post_init__(self) -> None:
        if self.forecaster_term not in FORECASTER_TERMS:
            raise ParameterError(f"forecaster_term={self.forecaster_term!r}; choose one of {FORECASTER_TERMS}")
        if self.planner_sign not in (1.0, -1.0) or self.lam < 0 or self.tau <= 0 or self.eps <= 0:
            raise ParameterError("planner_sign must be +1 or -1; lam >= 0; tau, eps > 0")
        if self.forecaster_lam is not None and self.forecaster_lam < 0:
            raise ParameterError("forecaster_lam must be >= 0")

    @property
    def lam_forecaster(self) -> float:
        return self.lam if self.forecaster_lam is None else self.forecaster_lam


def _obs_len(model: nn.Module) -> int:
    cfg = getattr(model, "config", None)
    return int(getattr(cfg, "obs_len", OBS_LEN))


def planner_step_loss(model: nn.Module, batch: MotionBatch, game: GameLoss = GameLoss()) -> Tensor:
    """The planner's step of joint pretraining: ADE_ego + sign * lambda * regret against sg(pred_hat)."""
    plan_gt, _, valid = batch.future(_obs_len(model))
    out = model(batch)
    r = regret(out.plan, plan_gt, out.pred.detach(), valid, game.tau, game.eps)
    return ade(out.plan, plan_gt) + game.planner_sign * game.lam * r.mean()


def forecaster_step_loss(model: nn.Module, batch: MotionBatch, game: GameLoss = GameLoss()) -> Tensor:
    """The forecaster's step of joint pretraining: ADE_neigh plus the ``forecaster_term``."""
    plan_gt, pred_gt, valid = batch.future(_obs_len(model))
    out = model(batch)
    loss = ade(out.pred, pred_gt, valid)
    if game.forecaster_term == "paper":
        gap = collision_cost(plan_gt, pred_gt, valid, game.tau, game.eps) - collision_cost(
            plan_gt, out.pred, valid, game.tau, game.eps
        )
        return loss + game.lam_forecaster * gap.mean()
    if game.forecaster_term == "none":
        return loss
    sign = -1.0 if game.forecaster_term == "adversarial" else 1.0
    r = regret(out.plan.detach(), plan_gt, out.pred, valid, game.tau, game.eps)
    return loss + sign * game.lam_forecaster * r.mean()


def plan_loss(
    model: nn.Module,
    batch: MotionBatch,
    *,
    frozen: nn.Module | None = None,
    lam: float = LAMBDA_COL,
    tau: float = TAU,
    eps: float = EPS,
) -> Tensor:
    """Planner fine-tuning: ADE_ego + lambda * regret against frozen predictions.

    The predictions come from ``frozen`` (e.g. the pretrained model, run in eval mode without
    gradient) or, without it, from ``model`` itself, detached. Use ``functools.partial`` to bind them.
    """
    plan_gt, _, valid = batch.future(_obs_len(model))
    out = model(batch)
    if frozen is None:
        others = out.pred.detach()
    else:
        with torch.no_grad():
            others = frozen.eval()(batch).pred.detach()
    return ade(out.plan, plan_gt) + lam * regret(out.plan, plan_gt, others, valid, tau, eps).mean()


def pred_loss(model: nn.Module, batch: MotionBatch) -> Tensor:
    """Predictor fine-tuning: ADE over the valid future steps of the neighbours."""
    _, pred_gt, valid = batch.future(_obs_len(model))
    return ade(model(batch).pred, pred_gt, valid)
