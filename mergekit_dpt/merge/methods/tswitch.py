"""``tswitch``: T-Switch binary task vectors (Qi et al., CVPR 2025, "Less is More"), merged.

Per task and per tensor (0-d tensors keep their full delta): among the positive entries keep the
floor(|P| (1 - r)) largest (ties at the threshold kept), the same for the negative entries by
magnitude; when that count is 0 the whole sign group is kept, as the reference does. The kept
entries become the sign vector B (activation and polarity switches) times one scale per tensor,
alpha = ||kept||_2 / ||B||_2 (the scaling knob). The switched vectors are merged as
theta_0 + lambda sum_t w_t alpha_t B_t; Auto-Switch's per-query weights are weights summing to 1.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction

import torch

from mergekit_dpt.merge import steps
from mergekit_dpt.merge.context import TaskTensor, TensorStats
from mergekit_dpt.merge.params import param, task_value
from mergekit_dpt.merge.spec import MethodSpec
from mergekit_dpt.select import MappingSource, TieRule, scope_sizes, select_scoped


@dataclass(frozen=True)
class TSwitchParams:
    drop_ratio: float | tuple[float, ...] = param(
        0.6, "fraction r of the positive and of the negative entries dropped per tensor "
        "(ViT scripts: 0.6, RoBERTa: 0.7)", low=0, high=1, high_open=True, per_task=True)
    lam: float = param(1.0, "scaling coefficient lambda of the summed switched vectors", name="lambda")


BLOCK = 1 << 18  # entries per block: bounds the selector's temporaries; fixes the order the scale is summed in


def switch_thresholds(delta: torch.Tensor, drop_ratio: float) -> tuple[float, float] | None:
    """(t+, t-): T-Switch keeps x >= t+ and x <= -t- (the k-th largest positive, and the k-th
    largest magnitude among the negatives; ``exact_ge``: ties kept); inf for an empty group.

    Two order statistics of the whole tensor (the positives are its largest entries, the negatives
    its smallest) by partitions (NumPy's are SIMD; its counts too). None for a tensor with a NaN
    or not float32 on the CPU (then :func:`switch_keep_masks`, the radix selection).
    """
    import numpy as np

    if delta.dtype != torch.float32 or delta.device.type != "cpu":
        return None
    flat = delta.reshape(-1).numpy()
    positives = negatives = nonzero = 0
    for start in range(0, flat.size, BLOCK):  # block by block: the comparisons stay in cache
        part = flat[start : start + BLOCK]
        positives += int(np.count_nonzero(part > 0))
        negatives += int(np.count_nonzero(part < 0))
        nonzero += int(np.count_nonzero(part))
    if nonzero != positives + negatives:  # a NaN
        return None
    keep = 1 - Fraction(str(drop_ratio))
    kept_pos = math.floor(positives * keep) or positives  # too few entries: keep the whole group
    kept_neg = math.floor(negatives * keep) or negatives
    n = flat.size
    ordered = flat.copy()
    high = low = math.inf
    if kept_pos:
        ordered.partition(n - kept_pos)
        high = float(ordered[n - kept_pos])
    if kept_neg:  # the negatives lie below the positive order statistic
        part = ordered[: n - kept_pos] if kept_pos else ordered
        part.partition(kept_neg - 1)
        low = -float(part[kept_neg - 1])
    return high, low


def switch_keep(part: torch.Tensor, thresholds: tuple[float, float]) -> torch.Tensor:
    """The entries of ``part`` T-Switch keeps, given :func:`switch_thresholds`."""
    high, low = thresholds
    return (part >= high) | (part <= -low)


def switch_keep_masks(delta: torch.Tensor, drop_ratio: float, blocks: list[slice]) -> list[torch.Tensor]:
    """Per block, the entries T-Switch keeps (top (1 - r) of the positives and of the negatives).

    One exact selection over the whole tensor (``exact_ge``: no tie quotas), so the blocks change nothing.
    The general route (any dtype, NaN); :func:`switch_thresholds` is the fast one.
    """
    tensors: dict[str, torch.Tensor] = {}
    eligible: dict[str, torch.Tensor] = {}
    scope_of: dict[str, int] = {}
    for c, sl in enumerate(blocks):
        part = delta[sl]
        for group, mask in ((0, part > 0), (1, part < 0)):
            name = f"{group}/{c}"
            tensors[name], eligible[name], scope_of[name] = part, mask, group
    source = MappingSource(tensors)
    sizes = scope_sizes(source, scope_of, eligible)
    keep = 1 - Fraction(str(drop_ratio))
    requests = []
    for group in (0, 1):
        size = sizes.get(group, 0)
        count = math.floor(size * keep)
        requests.append((group, count if count > 0 else size))  # too few entries: keep the whole group
    positive, negative = select_scoped(source, requests, TieRule.EXACT_GE, scope_of, eligible)
    return [positive.mask(f"0/{c}", delta[sl], eligible[f"0/{c}"]) | negative.mask(f"1/{c}", delta[sl],
            eligible[f"1/{c}"]) for c, sl in enumerate(blocks)]


def tswitch_prepare(delta: torch.Tensor, task: TaskTensor, p: TSwitchParams) -> torch.Tensor:
    """Replace one task's delta of one tensor by its switched form alpha * B, in place."""
    import numpy as np

    if len(task.shape) == 0:
        return delta
    blocks = [slice(i, min(i + BLOCK, delta.numel())) for i in range(0, delta.numel(), BLOCK)]
    drop_ratio = task_value(p.drop_ratio, task.task)
    thresholds = switch_thresholds(delta, drop_ratio)
    masks = switch_keep_masks(delta, drop_ratio, blocks) if thresholds is None else []
    squares, nnz = 0.0, 0
    kept = torch.empty(min(BLOCK, delta.numel()), dtype=delta.dtype)
    wide = torch.empty(kept.numel(), dtype=torch.float64)
    for c, sl in enumerate(blocks):
        part = delta[sl]
        keep = switch_keep(part, thresholds) if thresholds is not None else masks[c]
        block = steps.keep_only_(kept[: part.numel()].copy_(part), keep)
        squares += float(wide[: part.numel()].copy_(block).square_().sum())  # = block.double().square().sum()
        nnz += int(np.count_nonzero(block.numpy())) if thresholds is not None else int(torch.count_nonzero(block))
        torch.sign(block, out=part)
    alpha = math.sqrt(squares / nnz) if nnz else 0.0
    return delta.mul_(alpha)


def tswitch_combine(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
                    p: TSwitchParams, stats: TensorStats) -> torch.Tensor:
    return steps.task_sum(deltas, weights, p.lam)


TSWITCH = MethodSpec(
    name="tswitch",
    summary="T-Switch: per-tensor binary task vectors (sign x scale, top (1-r) per sign), summed.",
    reference="Qi et al., 'Less is More: Efficient Model Merging with Binary Task Switch', CVPR 2025 "
              "(arXiv 2412.00054); lfy-123/Binary-Task-Switch.",
    params=TSwitchParams,
    combine=tswitch_combine,
    prepare=tswitch_prepare,
    elementwise=True,
)

SPECS = (TSWITCH,)
