"""``consensus``: Consensus Merging with TALL masks (Wang, Dimitriadis et al., ICML 2024).

The multi-task vector tau_MTL is task arithmetic's sum_t w_t tau_t (``multitask=task_arithmetic``)
or TIES with K = 20 and dis-sum over the whole model (``multitask=ties``). Each task's TALL mask keeps
the coordinates where the task's own vector dominates what the merge adds on top of it,
m_t = 1(|tau_t| > lambda_t |tau_MTL - tau_t|) (strict, as the reference). Coordinates kept by at least
k masks survive (k = 2 drops "selfish" and "catastrophic" weights, k = 0 reduces to tau_MTL):
theta = theta_0 + lambda * consensus * tau_MTL.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from mergekit_dpt.merge import steps
from mergekit_dpt.merge.context import TensorStats
from mergekit_dpt.merge.params import param, task_value
from mergekit_dpt.merge.spec import MethodSpec
from mergekit_dpt.merge.stats import NO_REQUEST, Request, TopK
from mergekit_dpt.select import TieRule


@dataclass(frozen=True)
class ConsensusParams:
    k: int = param(2, "keep coordinates that at least k TALL masks keep (2 drops selfish and catastrophic "
        "weights)", low=0)
    tall_lambda: float | tuple[float, ...] = param(
        0.4, "lambda_t of the TALL masks |tau_t| > lambda_t |tau_MTL - tau_t| (the "
        "reference picks it per task from 0.2..0.6 on validation data)", low=0, per_task=True)
    multitask: str = param("task_arithmetic", "the multi-task vector: task_arithmetic (sum) or ties (K = 20, "
        "dis-sum, global)", choices=("task_arithmetic", "ties"))
    lam: float = param(1.0, "scaling coefficient alpha of the masked multi-task vector (the reference picks it "
        "from 0.1..1.0 on validation data)", name="lambda")


def consensus_stats(p: ConsensusParams, num_tasks: int) -> Request:
    if p.multitask != "ties":
        return NO_REQUEST
    # tall_masks' use_ties: TIES with K = 20 over the whole model, the majority sign, dis-sum
    trim = TopK((20.0,) * num_tasks, TieRule.TIES_REFERENCE, "global")
    return Request(trim, trim=False, masks=True, majority_sign=True)  # the TALL masks need the untrimmed deltas


def consensus_combine(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
                      p: ConsensusParams, stats: TensorStats) -> torch.Tensor:
    weighted = [d * w for d, w in zip(deltas, weights)]
    if p.multitask == "ties":
        trimmed = [steps.trim(d, m) * w for d, m, w in zip(deltas, stats.masks, weights)]
        multi = steps.disjoint_merge(trimmed, weights, steps.elect_sign(trimmed, stats.majority_sign), "sum")
    else:
        multi = steps.weighted_sum(weighted, [1.0] * len(weighted))
    lambdas = [task_value(p.tall_lambda, t) for t in range(len(deltas))]
    keep = steps.consensus_mask(steps.tall_masks(weighted, multi, lambdas), p.k)
    return steps.trim(multi, keep) * p.lam


CONSENSUS = MethodSpec(
    name="consensus",
    summary="Consensus Merging: keep the coordinates at least k tasks' TALL masks agree on.",
    reference="Wang, Dimitriadis et al., 'Localizing Task Information for Improved Model Merging and "
              "Compression', ICML 2024 (arXiv 2405.07813); nik-dim/tall_masks.",
    params=ConsensusParams,
    combine=consensus_combine,
    stats=consensus_stats,
    elementwise=True,
)

SPECS = (CONSENSUS,)
