"""``breadcrumbs``: Model Breadcrumbs (Davari & Belilovsky, ECCV 2024), per row as the reference.

Per tensor and per row (the last dimension; a 1-D tensor is one row, 0-d tensors are kept whole):
remove the floor(n gamma) largest |tau| of the row (the outliers), then keep the floor(n beta)
largest of the rest; merge by task arithmetic. Ranks break ties by position.

mergekit's ``breadcrumbs`` / ``breadcrumbs_ties`` are the same idea with other rules, reached through
parameters (the YAML reader sets them): ``scope=tensor`` ranks the whole tensor; ``outliers=mergekit``
counts as mergekit 0.1.5's ``magnitude_outliers`` (keep int(beta N) after removing int(gamma N)
outliers, fewer when beta + gamma > 1 so that int(beta N) stay; beta >= 100% keeps the tensor
untouched, outliers included); ``rescale=l1`` scales the kept entries back to the
L1 norm of the task vector; ``consensus`` elects the sign of the weighted sum (0 -> +) and merges
the agreeing entries; ``normalize`` divides by the summed (agreeing) weights.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction

import torch

from mergekit_dpt.merge import steps
from mergekit_dpt.merge.context import TaskTensor, TensorStats
from mergekit_dpt.merge.methods.ties import elect_and_merge
from mergekit_dpt.merge.params import param, task_value
from mergekit_dpt.merge.spec import MethodSpec


@dataclass(frozen=True)
class BreadcrumbsParams:
    k: float | tuple[float, ...] = param(
        15.0, "beta in percent: share of each row kept after removing the outliers (code's "
        "search start: 15)", low=0, high=100, low_open=True, per_task=True)
    gamma: float | tuple[float, ...] = param(
        0.6, "percent of each row's largest entries removed first (code's search start: 0.6)",
        low=0, high=100, per_task=True)
    lam: float = param(0.2, "scaling coefficient alpha (code's search start: 0.2; README example: 0.4)", name="lambda")
    scope: str = param("row", "rank within each row (the reference) or over the whole tensor (mergekit)",
        choices=("row", "tensor"))
    outliers: str = param("paper", "counting rule: floor counts (paper) or mergekit's magnitude_outliers",
        choices=("paper", "mergekit"))
    rescale: str = param("none", "rescale the kept entries to the task vector's L1 norm (mergekit rescale)",
        choices=("none", "l1"))
    consensus: bool = param(False, "elect the sign of the weighted sum and merge the agreeing entries "
        "(mergekit breadcrumbs_ties)")
    normalize: bool = param(False, "divide by the summed weights (of the agreeing tasks with consensus)")


def floor_percent(n: int, percent: float) -> int:
    """floor(n * percent / 100) in exact decimal arithmetic (0 allowed)."""
    return int(n * Fraction(str(percent)) // 100)


def _mergekit_counts(n: int, beta: float, gamma: float) -> tuple[int, int] | None:
    """(outliers removed, entries kept) by mergekit's rule; None keeps the tensor as it is."""
    if beta >= 100:
        return None
    keep = int(beta / 100 * n)
    return min(int(gamma / 100 * n), n - keep), keep


def _l1_rescale(kept: torch.Tensor, original: torch.Tensor) -> torch.Tensor:
    before, after = float(original.abs().sum()), float(kept.abs().sum())
    return kept if before < 1e-7 or after < 1e-7 else kept * (before / after)


def breadcrumbs_prepare(delta: torch.Tensor, task: TaskTensor, p: BreadcrumbsParams) -> torch.Tensor:
    if len(task.shape) == 0 or delta.numel() == 0:
        return delta
    beta, gamma = task_value(p.k, task.task), task_value(p.gamma, task.task)
    shaped = delta.view(1, -1) if p.scope == "tensor" else delta.view(-1, task.shape[-1])
    n = shaped.shape[-1]
    if p.outliers == "mergekit":
        counts = _mergekit_counts(n, beta, gamma)
        if counts is None:
            return delta
        drop_top, keep = counts
    else:
        drop_top, keep = floor_percent(n, gamma), floor_percent(n, beta)
    original = delta.clone() if p.rescale == "l1" else None
    blocks = steps.row_blocks(shaped)  # the windows (NumPy partitions) run ahead on --threads threads
    for block, window in zip(blocks, steps.ordered_map(lambda b: steps.rank_window(b, drop_top, keep), blocks)):
        steps.keep_only_(block, window)
    return delta if original is None else delta.copy_(_l1_rescale(delta, original))


def breadcrumbs_combine(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
                        p: BreadcrumbsParams, stats: TensorStats) -> torch.Tensor:
    if p.consensus:
        return elect_and_merge(deltas, weights, 1.0, "mean" if p.normalize else "sum") * p.lam
    return steps.task_sum(deltas, weights, p.lam, p.normalize)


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
