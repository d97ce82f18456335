"""``ties``: trim -> elect sign -> disjoint merge (Yadav et al., NeurIPS 2023).

The reference (prateeky2806/ties-merging) trims every task vector to its top-K% magnitudes over
the **whole model** with the ``ties_reference`` count (k+1 kept), elects sign(sum_t tau_t) and gives a
zero sum the global majority sign sign(sum over coordinates of the elected signs), then averages the
agreeing entries (dis-mean) and scales by lambda (K = 20, lambda = 1). mergekit and PEFT trim **per
tensor** with an exact count and send a zero sum to +1: ``scope=tensor rule=exact_count
zero_sign=positive min_keep=1`` reproduces mergekit (its ``normalize: false`` is ``disjoint=sum``).

With weights, the election and the merge use the weighted deltas w_t tau_t, and ``mean`` divides
by the summed weights of the agreeing tasks (mergekit's rule; the paper has no weights).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from mergekit_dpt.merge import steps
from mergekit_dpt.merge.context import TensorStats
from mergekit_dpt.merge.params import PerTask, param, per_task
from mergekit_dpt.merge.spec import MethodSpec
from mergekit_dpt.merge.stats import Request, TopK
from mergekit_dpt.select import TieRule

RULES = tuple(r.value for r in TieRule)


def k_param(default: float, help: str) -> PerTask:
    value: PerTask = param(default, help, low=0, high=100, low_open=True, per_task=True)
    return value


@dataclass(frozen=True)
class TiesParams:
    k: float | tuple[float, ...] = k_param(20.0, "percent of each task vector kept by the trim (100 = no trim)")
    scope: str = param("global", "top-K over the whole model (TIES paper) or per tensor (mergekit, PEFT)",
        choices=("global", "tensor"))
    rule: str = param("ties_reference", "tie rule of the trim (ties_reference keeps k+1, as the TIES code)",
        choices=RULES)
    zero_sign: str = param("global_majority", "sign of a zero elected sum: the global majority sign (TIES) "
        "or + (PEFT, mergekit)", choices=("global_majority", "positive"))
    disjoint: str = param("mean", "how agreeing entries combine: mean (dis-mean), sum (FusionBench), max",
        choices=steps.MERGE_MODES)
    lam: float = param(1.0, "scaling coefficient lambda (FusionBench uses 0.3 with disjoint=sum)", name="lambda")
    min_keep: int = param(0, "per-tensor scope: keep at least this many entries per tensor (mergekit: 1)", low=0)
    elect: str = param("weighted", "sign election and divisor: on the weighted deltas, divided by the summed "
        "weights (TIES, mergekit), or unweighted, divided by the count of agreeing tasks (PEFT)",
        choices=("weighted", "unweighted"))


def trim_request(k: PerTask, rule: str, scope: str, min_keep: int, num_tasks: int) -> TopK | None:
    """The TIES trim: top-K% of each task vector (None when K = 100 keeps everything)."""
    percent, tie_rule = per_task(k, num_tasks), TieRule.parse(rule)
    if all(v == 100 for v in percent) and tie_rule is not TieRule.STRICT_GT:
        return None
    return TopK(percent, tie_rule, scope, min_keep)


def zero_sign(choice: str, stats: TensorStats) -> float:
    """The sign a zero elected sum takes: + (PEFT, mergekit) or the global majority sign (TIES)."""
    return 1.0 if choice == "positive" else stats.majority_sign


def elect_and_merge(deltas: Sequence[torch.Tensor], weights: Sequence[float], zero: float,
                    disjoint: str, elect: str = "weighted") -> torch.Tensor:
    """Elect the sign of sum_t w_t tau_t, then merge the agreeing entries (TIES steps 2 and 3).

    ``elect="unweighted"`` is PEFT's rule: the sign of sum_t tau_t, and the agreeing weighted entries
    divided by how many tasks agree (the same as "weighted" when every weight is 1)."""
    weighted = steps.weighted(deltas, weights)
    if elect == "weighted":
        return steps.disjoint_merge(weighted, weights, steps.elect_sign(weighted, zero), disjoint)
    return steps.disjoint_merge(weighted, (1.0,) * len(weights), steps.elect_sign(deltas, zero), disjoint)


def ties_stats(p: TiesParams, num_tasks: int) -> Request:
    return Request(trim_request(p.k, p.rule, p.scope, p.min_keep, num_tasks),
                   majority_sign=p.zero_sign == "global_majority")


def ties_combine(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
                 p: TiesParams, stats: TensorStats) -> torch.Tensor:
    """The deltas arrive trimmed to their top-K% (step 1, the engine's selection)."""
    return elect_and_merge(deltas, weights, zero_sign(p.zero_sign, stats), p.disjoint, p.elect) * p.lam


def zero_elections(deltas: Sequence[torch.Tensor], weights: tuple[float, ...], p: TiesParams,
                   elected: torch.Tensor) -> torch.Tensor:
    """Where the elected sum is exactly 0: the only entries that take the global majority sign.

    ``elected`` is sign(sum_t w_t delta_t), the weighted election (PEFT's unweighted one is recomputed)."""
    if p.elect == "weighted":
        return elected == 0
    return steps.elect_sign(list(deltas)) == 0


TIES = MethodSpec(
    name="ties",
    summary="TIES-Merging: trim to the top-K%, elect the sign by mass, average the agreeing entries.",
    reference="Yadav et al., 'TIES-Merging', NeurIPS 2023 (arXiv 2306.01708); prateeky2806/ties-merging.",
    params=TiesParams,
    combine=ties_combine,
    stats=ties_stats,
    elementwise=True,
    sign_dependent=zero_elections,
)

SPECS = (TIES,)
