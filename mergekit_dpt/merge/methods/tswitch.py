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


def switch_keep_masks(delta: torch.Tensor, drop_ratio: float, blocks: list[slice]) -> list[torch.Tensor]:
    """Per block, the entries T-Switch keeps (top (1 - r) of the positives and of the negatives).

    One exact selection over the whole tensor (``exact_ge``: no tie quotas), so the blocks change nothing.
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
    if len(task.shape) == 0:
        return delta
    blocks = [slice(i, min(i + BLOCK, delta.numel())) for i in range(0, delta.numel(), BLOCK)]
    squares, nnz = 0.0, 0
    for sl, keep in zip(blocks, switch_keep_masks(delta, task_value(p.drop_ratio, task.task), blocks)):
        kept = steps.trim(delta[sl], keep)
        squares += float(kept.double().square().sum())
        nnz += int(torch.count_nonzero(kept))
        delta[sl] = torch.sign(kept)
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
