"""``linear`` (weighted average of checkpoints) and ``task_arithmetic`` (theta_0 + lambda sum w_t tau_t)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge import steps
from mergekit_dpt.merge.context import TensorContext
from mergekit_dpt.merge.params import param
from mergekit_dpt.merge.registry import MethodSpec


@dataclass(frozen=True)
class LinearParams:
    normalize: bool = param(True, "divide by the sum of the weights, i.e. a weighted average (mergekit default)")


def _check_weight_sum(normalize: bool, weights: tuple[float, ...]) -> None:
    if normalize and abs(sum(weights)) < 1e-12:
        raise ParameterError(f"the weights {list(weights)} sum to 0; give other weights or normalize=false")


def linear_combine(ctx: TensorContext, p: LinearParams) -> torch.Tensor:
    """sum_t w_t theta_t (/ sum_t w_t), written as a change of the base: the result minus theta_0."""
    total = sum(ctx.weights)
    for sl in ctx.chunks():
        merged = steps.weighted_sum([d[sl] for d in ctx.deltas], ctx.weights)
        if p.normalize:
            merged = merged / total
        elif total != 1:
            merged = merged + (total - 1) * ctx.base[sl]  # sum_t w_t theta_t - theta_0
        ctx.out[sl] = merged
    return ctx.out


LINEAR = MethodSpec(
    name="linear",
    summary="Weighted average of the checkpoints: sum_t w_t theta_t / sum_t w_t.",
    reference="Wortsman et al., 'Model soups', ICML 2022 (arXiv 2203.05482); mergekit 'linear'.",
    params=LinearParams,
    combine=linear_combine,
    needs_base=False,
    validate=lambda p, w: _check_weight_sum(p.normalize, w),
)


@dataclass(frozen=True)
class TaskArithmeticParams:
    lam: float = param(1.0, "scaling coefficient lambda (task_vectors README: 0.8 for two tasks; FusionBench 0.3)",
        name="lambda")
    normalize: bool = param(False, "divide the weighted sum by the sum of the weights (mergekit option)")


def task_arithmetic_combine(ctx: TensorContext, p: TaskArithmeticParams) -> torch.Tensor:
    scale = p.lam / sum(ctx.weights) if p.normalize else p.lam
    for sl in ctx.chunks():
        ctx.out[sl] = steps.weighted_sum([d[sl] for d in ctx.deltas], ctx.weights) * scale
    return ctx.out


TASK_ARITHMETIC = MethodSpec(
    name="task_arithmetic",
    summary="Task arithmetic: theta_0 + lambda * sum_t w_t tau_t.",
    reference="Ilharco et al., 'Editing models with task arithmetic', ICLR 2023; mlfoundations/task_vectors.",
    params=TaskArithmeticParams,
    combine=task_arithmetic_combine,
    validate=lambda p, w: _check_weight_sum(p.normalize, w),
)

SPECS = (LINEAR, TASK_ARITHMETIC)
