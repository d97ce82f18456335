"""``linear`` (weighted average of checkpoints) and ``task_arithmetic`` (theta_0 + lambda sum w_t tau_t)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge import steps
from mergekit_dpt.merge.context import TensorStats
from mergekit_dpt.merge.params import param
from mergekit_dpt.merge.spec import MethodSpec


@dataclass(frozen=True)
class LinearParams:
    normalize: bool = param(True, "divide by the sum of the weights, i.e. a weighted average (mergekit default)")


def check_weight_sum(normalize: bool, weights: tuple[float, ...]) -> None:
    """Refuse ``normalize`` with weights that sum to 0."""
    if normalize and abs(sum(weights)) < 1e-12:
        raise ParameterError(f"the weights {list(weights)} sum to 0; give other weights or normalize=false")


def linear_combine(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
                   p: LinearParams, stats: TensorStats) -> torch.Tensor:
    """sum_t w_t theta_t (/ sum_t w_t), written as a change of the base: the result minus theta_0."""
    total = sum(weights)
    merged = steps.weighted_sum(deltas, weights)
    if p.normalize:
        return merged / total
    if total == 1:
        return merged
    if base is None:
        raise ParameterError("linear with normalize=false and weights not summing to 1 needs the base")
    return merged + (total - 1) * base  # sum_t w_t theta_t - theta_0


LINEAR = MethodSpec(
    name="linear",
    summary="Weighted average of the checkpoints: sum_t w_t theta_t / sum_t w_t.",
    reference="Wortsman et al., 'Model soups', ICML 2022 (arXiv 2203.05482); mergekit 'linear'.",
    params=LinearParams,
    combine=linear_combine,
    needs_base=False,
    check=lambda p, w: check_weight_sum(p.normalize, w),
    elementwise=True,
)


@dataclass(frozen=True)
class TaskArithmeticParams:
    lam: float = param(1.0, "scaling coefficient lambda (task_vectors README: 0.8 for two tasks; FusionBench 0.3)",
        name="lambda")
    normalize: bool = param(False, "divide the weighted sum by the sum of the weights (mergekit option)")


def task_arithmetic_combine(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
                            p: TaskArithmeticParams, stats: TensorStats) -> torch.Tensor:
    return steps.task_sum(deltas, weights, p.lam, p.normalize)


TASK_ARITHMETIC = MethodSpec(
    name="task_arithmetic",
    summary="Task arithmetic: theta_0 + lambda * sum_t w_t tau_t.",
    reference="Ilharco et al., 'Editing models with task arithmetic', ICLR 2023; mlfoundations/task_vectors.",
    params=TaskArithmeticParams,
    combine=task_arithmetic_combine,
    check=lambda p, w: check_weight_sum(p.normalize, w),
    elementwise=True,
)

SPECS = (LINEAR, TASK_ARITHMETIC)
