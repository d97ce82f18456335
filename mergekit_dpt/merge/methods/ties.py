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
from mergekit_dpt.merge.context import TensorContext
from mergekit_dpt.merge.params import PerTask, param, per_task
from mergekit_dpt.merge.registry import MethodSpec
from mergekit_dpt.merge.stats import ModelSum, StatRequest, TopK
from mergekit_dpt.select import TieRule

RULES = tuple(r.value for r in TieRule)
TRIM = "trim"
MAJORITY = "majority"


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


@dataclass(frozen=True)
class TiesCore:
    """The parts of TIES other methods reuse (DARE-TIES, DELLA, consensus)."""

    trim: str | None  # label of the TopK statistic to trim with, or None
    zero_sign: str
    disjoint: str


def ties_requests(k: tuple[float, ...], rule: str, scope: str, min_keep: int, core: TiesCore) -> list[StatRequest]:
    """TopK for the trim (unless K = 100 everywhere) plus the majority sign when it is needed."""
    requests: list[StatRequest] = []
    tie_rule = TieRule.parse(rule)
    if core.trim is not None and not (all(v == 100 for v in k) and tie_rule is not TieRule.STRICT_GT):
        requests.append(TopK(core.trim, k, tie_rule, scope, min_keep))
    if core.zero_sign == "global_majority":
        requests.append(ModelSum(MAJORITY, lambda ctx: majority_contribution(ctx, core)))
    return requests


def weighted_chunk(ctx: TensorContext, core: TiesCore, c: int, sl: slice) -> list[torch.Tensor]:
    """w_t * trim(tau_t) of chunk ``c`` for every task, computed in place in ``ctx.deltas``.

    Call it once per chunk: it overwrites that chunk of the deltas.
    """
    trimmed = core.trim is not None and core.trim in ctx.selections
    out = []
    for t, w in enumerate(ctx.weights):
        part = ctx.trim_(core.trim, t, c) if trimmed else ctx.deltas[t][sl]  # type: ignore[arg-type]
        out.append(part if w == 1 else part.mul_(w))
    return out


def majority_contribution(ctx: TensorContext, core: TiesCore) -> float:
    """This tensor's share of sum_p sign(sum_t w_t trimmed_t,p)."""
    total = 0.0
    for c, sl in enumerate(ctx.chunks()):
        total += float(steps.elect_sign(weighted_chunk(ctx, core, c, sl)).sum())
    return total


def zero_sign_value(ctx: TensorContext, core: TiesCore) -> float:
    if core.zero_sign == "positive":
        return 1.0
    majority = ctx.statistic(MAJORITY)
    return 1.0 if majority > 0 else (-1.0 if majority < 0 else 0.0)


def ties_merge_chunks(ctx: TensorContext, core: TiesCore, scale: float, out: torch.Tensor) -> torch.Tensor:
    """out = scale * disjoint_merge(elect(w_t trim(tau_t))) chunk by chunk."""
    zero = zero_sign_value(ctx, core)
    for c, sl in enumerate(ctx.chunks()):
        weighted = weighted_chunk(ctx, core, c, sl)
        sign = steps.elect_sign(weighted, zero, out=ctx.scratch.get("sign", sl.stop - sl.start, ctx.base.dtype))
        merged = steps.disjoint_merge(weighted, ctx.weights, sign, core.disjoint, out=out[sl])
        if scale != 1:
            merged.mul_(scale)
    return out


def _core(p: TiesParams) -> TiesCore:
    return TiesCore(TRIM, p.zero_sign, p.disjoint)


def ties_stats(p: TiesParams, num_tasks: int) -> Sequence[StatRequest]:
    return ties_requests(per_task(p.k, num_tasks), p.rule, p.scope, p.min_keep, _core(p))


def ties_combine(ctx: TensorContext, p: TiesParams) -> torch.Tensor:
    return ties_merge_chunks(ctx, _core(p), p.lam, ctx.out)


TIES = MethodSpec(
    name="ties",
    summary="TIES-Merging: trim to the top-K%, elect the sign by mass, average the agreeing entries.",
    reference="Yadav et al., 'TIES-Merging', NeurIPS 2023 (arXiv 2306.01708); prateeky2806/ties-merging.",
    params=TiesParams,
    combine=ties_combine,
    stats=ties_stats,
)

SPECS = (TIES,)
