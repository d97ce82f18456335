"""``breadcrumbs``: Model Breadcrumbs (Davari & Belilovsky, ECCV 2024), per row as the reference.

Per tensor and per row (the last dimension; a 1-D tensor is one row, 0-d tensors are kept whole):
remove the floor(n gamma) largest |tau| of the row (the outliers), then keep the floor(n beta)
largest of the rest; merge by task arithmetic. Ranks break ties by position. (mergekit's
``breadcrumbs`` works per tensor and zeroes a whole tensor when floor(gamma N) = 0; not copied.)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction

import torch

from mergekit_dpt.merge import steps
from mergekit_dpt.merge.context import TaskTensor, TensorStats
from mergekit_dpt.merge.params import param, task_value
from mergekit_dpt.merge.registry import MethodSpec


@dataclass(frozen=True)
class BreadcrumbsParams:
    k: float | tuple[float, ...] = param(
        15.0, "beta in percent: share of each row kept after removing the outliers (code's "
        "search start: 15)", low=0, high=100, low_open=True, per_task=True)
    gamma: float | tuple[float, ...] = param(
        0.6, "percent of each row's largest entries removed first (code's search start: 0.6)",
        low=0, high=100, per_task=True)
    lam: float = param(0.2, "scaling coefficient alpha (code's search start: 0.2; README example: 0.4)", name="lambda")


def floor_percent(n: int, percent: float) -> int:
    """floor(n * percent / 100) in exact decimal arithmetic (0 allowed)."""
    return int(n * Fraction(str(percent)) // 100)


def breadcrumbs_prepare(delta: torch.Tensor, task: TaskTensor, p: BreadcrumbsParams) -> torch.Tensor:
    if len(task.shape) == 0 or delta.numel() == 0:
        return delta
    row = task.shape[-1]
    drop_top = floor_percent(row, task_value(p.gamma, task.task))
    keep = floor_percent(row, task_value(p.k, task.task))
    shaped = delta.view(-1, row)
    for block in steps.row_blocks(shaped):
        block.copy_(steps.trim(block, steps.rank_window(block, drop_top, keep)))
    return delta


def breadcrumbs_combine(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
                        p: BreadcrumbsParams, stats: TensorStats) -> torch.Tensor:
    return steps.task_sum(deltas, weights, p.lam)


BREADCRUMBS = MethodSpec(
    name="breadcrumbs",
    summary="Model Breadcrumbs: per row, drop the largest gamma% and keep the next beta%, then task arithmetic.",
    reference="Davari & Belilovsky, 'Model Breadcrumbs', ECCV 2024 (arXiv 2312.06795); rezazzr/breadcrumbs.",
    params=BreadcrumbsParams,
    combine=breadcrumbs_combine,
    prepare=breadcrumbs_prepare,
    elementwise=True,
)

SPECS = (BREADCRUMBS,)
