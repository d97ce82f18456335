"""DARE (Drop And REscale; Yu et al., ICML 2024) combined with linear, task arithmetic and TIES.

Every entry of every task vector is dropped with probability p, drawn from a generator seeded by
(seed, tensor name, task index), and the survivors are divided by 1 - p (``rescale=inverse``, the
paper; ``l1`` matches each tensor's L1 norm instead, as mergekit; ``none`` is "DropOnly").

* ``dare_linear``: theta_0 + sum_t w_t tau~_t / sum_t w_t (MergeLM ``average_merging``);
* ``dare_task_arithmetic``: theta_0 + lambda sum_t w_t tau~_t (MergeLM ``task_arithmetic``);
* ``dare_ties``: TIES on the dropped vectors. ``trim=true`` (the default) applies TIES' own top-K%
  trim after the drop, as MergeLM does; ``trim=false`` skips it, as PEFT and mergekit do.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from mergekit_dpt.merge import steps
from mergekit_dpt.merge.context import TaskTensor, TensorStats
from mergekit_dpt.merge.methods.linear import check_weight_sum
from mergekit_dpt.merge.methods.ties import RULES, elect_and_merge, k_param, trim_request, zero_sign
from mergekit_dpt.merge.params import PerTask, param, task_value
from mergekit_dpt.merge.spec import MethodSpec
from mergekit_dpt.merge.stats import Request

REFERENCE = "Yu et al., 'Language Models are Super Mario' (DARE), ICML 2024 (arXiv 2311.03099); yule-BUAA/MergeLM."
RESCALES = ("inverse", "l1", "none")


def p_param() -> PerTask:
    value: PerTask = param(0.9, "drop rate p: probability that an entry of a task vector is dropped (paper: 0.9)",
                           low=0, high=1, per_task=True)
    return value


def rescale_param() -> str:
    value: str = param("inverse", "rescale of the kept entries: 1/(1-p) (paper), l1 (mergekit) or none (DropOnly)",
                       choices=RESCALES)
    return value


def dare_drop(delta: torch.Tensor, task: TaskTensor, drop_rate: float, rescale: str) -> torch.Tensor:
    """One task's delta of one tensor, dropped and rescaled in place (one draw per element)."""
    wide = torch.empty(delta.numel(), dtype=torch.float64) if rescale == "l1" else None
    before = steps.abs_sum64(delta, wide) if wide is not None else 0.0  # wide now holds |delta| in float64
    steps.random_drop_(delta, drop_rate, task.generator("dare"), wide)  # = drop_and_rescale(random_keep(...))
    if rescale == "inverse" and drop_rate < 1:
        delta.div_(1.0 - drop_rate)
    if wide is not None:  # the dropped entries are zeroed in wide too: wide = |dropped delta| in float64
        delta.mul_(steps.l1_rescale_factor(before, float(wide.sum())))
    return delta


@dataclass(frozen=True)
class DareLinearParams:
    p: float | tuple[float, ...] = p_param()
    rescale: str = rescale_param()
    normalize: bool = param(True, "divide by the sum of the weights (a weighted average)")


@dataclass(frozen=True)
class DareTaskArithmeticParams:
    p: float | tuple[float, ...] = p_param()
    rescale: str = rescale_param()
    lam: float = param(1.0, "scaling coefficient lambda (MergeLM LLM examples: 1.0)", name="lambda")
    normalize: bool = param(False, "divide the weighted sum by the sum of the weights (mergekit dare_linear)")


@dataclass(frozen=True)
class DareTiesParams:
    p: float | tuple[float, ...] = p_param()
    rescale: str = rescale_param()
    trim: bool = param(True, "apply TIES' top-K% trim after the drop (MergeLM); false as PEFT and mergekit")
    k: float | tuple[float, ...] = k_param(
        20.0, "percent kept by the TIES trim (MergeLM param_value_mask_rate 0.8 = keep 20)")
    scope: str = param("global", "scope of the trim: the whole model (MergeLM) or each tensor",
        choices=("global", "tensor"))
    rule: str = param("ties_reference", "tie rule of the trim", choices=RULES)
    zero_sign: str = param("global_majority", "sign of a zero elected sum: global majority (MergeLM) or + "
        "(PEFT, mergekit)", choices=("global_majority", "positive"))
    disjoint: str = param("mean", "how agreeing entries combine (mergekit normalize=false is sum)",
        choices=steps.MERGE_MODES)
    lam: float = param(1.0, "scaling coefficient lambda", name="lambda")


DareParams = DareLinearParams | DareTaskArithmeticParams | DareTiesParams


def dare_prepare(delta: torch.Tensor, task: TaskTensor, p: DareParams) -> torch.Tensor:
    return dare_drop(delta, task, task_value(p.p, task.task), p.rescale)


def dare_linear_combine(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
                        p: DareLinearParams, stats: TensorStats) -> torch.Tensor:
    return steps.task_sum(deltas, weights, 1.0, p.normalize)


def dare_ta_combine(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
                    p: DareTaskArithmeticParams, stats: TensorStats) -> torch.Tensor:
    return steps.task_sum(deltas, weights, p.lam, p.normalize)


def dare_ties_stats(p: DareTiesParams, num_tasks: int) -> Request:
    trim = trim_request(p.k, p.rule, p.scope, 0, num_tasks) if p.trim else None
    return Request(trim, majority_sign=p.zero_sign == "global_majority")


def dare_ties_combine(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
                      p: DareTiesParams, stats: TensorStats) -> torch.Tensor:
    """The deltas arrive dropped and rescaled (``prepare``), then trimmed (``trim=true``): TIES from there."""
    return elect_and_merge(deltas, weights, zero_sign(p.zero_sign, stats), p.disjoint) * p.lam


DARE_LINEAR = MethodSpec(
    name="dare_linear",
    summary="DARE drop-and-rescale, then the weighted average of the task vectors.",
    reference=REFERENCE,
    params=DareLinearParams,
    combine=dare_linear_combine,
    prepare=dare_prepare,
    uses_seed=True,
    elementwise=True,
    check=lambda p, w: check_weight_sum(p.normalize, w),
)
DARE_TASK_ARITHMETIC = MethodSpec(
    name="dare_task_arithmetic",
    summary="DARE drop-and-rescale, then task arithmetic theta_0 + lambda sum_t w_t tau~_t.",
    reference=REFERENCE,
    params=DareTaskArithmeticParams,
    combine=dare_ta_combine,
    prepare=dare_prepare,
    uses_seed=True,
    elementwise=True,
    check=lambda p, w: check_weight_sum(p.normalize, w),
)
DARE_TIES = MethodSpec(
    name="dare_ties",
    summary="DARE drop-and-rescale, then TIES (with its trim as MergeLM, or without as mergekit/PEFT).",
    reference=REFERENCE,
    params=DareTiesParams,
    combine=dare_ties_combine,
    prepare=dare_prepare,
    stats=dare_ties_stats,
    uses_seed=True,
    elementwise=True,
)

SPECS = (DARE_LINEAR, DARE_TASK_ARITHMETIC, DARE_TIES)
