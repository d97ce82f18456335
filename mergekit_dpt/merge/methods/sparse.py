"""``sparse`` (the DPT paper's Sparse Merging) and ``localize_stitch`` (He et al., TMLR 2025).

Both keep, per task, the top-K% coordinates of |tau_t| over the whole model and add them to theta_0;
they differ where several tasks keep the same coordinate and at ties:

* ``sparse``: theta_0 + lambda sum_t w_t M_t^(K) tau_t with M_t = 1(|tau_t| >= k-th largest)
  (``exact_ge``), overlaps summed (``overlap=sum``, the paper's formula; ``mean`` divides by the
  number of tasks claiming a coordinate). The headline setting is K = 1.
* ``localize_stitch`` (dataless): gamma_t = 1(|tau_t| > k-th largest) (``strict_gt``, as the
  reference ``create_basepatch``), stitched: a coordinate claimed by c tasks gets the mean of their
  values. ``localize=mask`` uses each task's ``--mask`` as gamma_t instead, e.g. a mask learned
  with :func:`mergekit_dpt.merge.learned_mask.learn_mask`.

A task with a DPT mask (``--mask``) is restricted to it before the top-K.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from mergekit_dpt.merge import steps
from mergekit_dpt.merge.context import TensorStats
from mergekit_dpt.merge.methods.ties import RULES, k_param
from mergekit_dpt.merge.params import param, per_task
from mergekit_dpt.merge.spec import MethodSpec
from mergekit_dpt.merge.stats import Request, TopK
from mergekit_dpt.select import TieRule

LOCALIZED = "localized"


@dataclass(frozen=True)
class SparseParams:
    k: float | tuple[float, ...] = k_param(
        1.0, "mask ratio K: percent of each task vector kept (paper: 1; its sweep 1-40)")
    scope: str = param("global", "top-K over the whole model (the paper's percentile) or per tensor",
        choices=("global", "tensor"))
    overlap: str = param("sum", "a coordinate kept by several tasks: sum (the paper) or mean", choices=("sum", "mean"))
    rule: str = param("exact_ge", "tie rule (exact_ge = 1(|tau| >= the K-th percentile), the paper)", choices=RULES)
    lam: float = param(1.0, "scaling coefficient lambda (the paper: 1)", name="lambda")
    dpt_masks: str = param("auto", "auto: a DPT material checkpoint is restricted to the <task>.mask.safetensors "
                           "written beside it; ignore: only --mask", choices=("auto", "ignore"))


def claimed_sum(deltas: Sequence[torch.Tensor], masks: Sequence[torch.Tensor], weights: Sequence[float],
                lam: float, overlap: str) -> torch.Tensor:
    """lambda sum_t w_t M_t tau_t, the deltas already restricted to M_t by the engine (its top-K trim).

    ``mean`` divides a coordinate by the number of tasks claiming it (``masks``, the M_t).
    """
    scaled = [w * lam for w in weights]
    if overlap == "sum":
        return steps.weighted_sum(deltas, scaled)  # = steps.masked_sum(deltas, masks, scaled)
    return steps.stitch(deltas, masks, scaled)


def sparse_stats(p: SparseParams, num_tasks: int) -> Request:
    top_k = TopK(per_task(p.k, num_tasks), TieRule.parse(p.rule), p.scope, label=LOCALIZED)
    return Request(top_k, masks=p.overlap == "mean")


def sparse_combine(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
                   p: SparseParams, stats: TensorStats) -> torch.Tensor:
    return claimed_sum(deltas, stats.masks, weights, p.lam, p.overlap)


SPARSE = MethodSpec(
    name="sparse",
    summary="Sparse Merging (DPT paper): theta_0 + sum_t M_t^(K) tau_t, top-K% per task over the whole model.",
    reference="Seo et al., 'Unified Prediction and Planning via Conflict-Aware Disjoint Parameter Training' "
              "(Sparse Merging); merge-methods.md section 8.",
    params=SparseParams,
    combine=sparse_combine,
    stats=sparse_stats,
    check=lambda p, w: "material_masks" if p.dpt_masks == "auto" else None,
    elementwise=True,
)


@dataclass(frozen=True)
class LocalizeStitchParams:
    k: float | tuple[float, ...] = k_param(
        5.0, "sparsity s in percent: the top-s% of each |tau_t| localized (language dataless: 5)")
    localize: str = param("dataless", "dataless (top-K% magnitudes) or mask (each task's --mask, e.g. learned)",
        choices=("dataless", "mask"))
    rule: str = param("strict_gt", "tie rule (strict_gt = |tau| > the k-th largest, the reference)", choices=RULES)
    lam: float = param(1.0, "scaling of the stitched vector (the reference has none: 1)", name="lambda")


def localize_stats(p: LocalizeStitchParams, num_tasks: int) -> Request:
    if p.localize == "mask":
        return Request(masks=True)  # M_t = the task's --mask
    return Request(TopK(per_task(p.k, num_tasks), TieRule.parse(p.rule), "global", label=LOCALIZED), masks=True)


def localize_combine(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
                     p: LocalizeStitchParams, stats: TensorStats) -> torch.Tensor:
    return claimed_sum(deltas, stats.masks, weights, p.lam, "mean")


LOCALIZE_STITCH = MethodSpec(
    name="localize_stitch",
    summary="Localize-and-Stitch: top-K% per task (strict >), overlapping coordinates averaged.",
    reference="He et al., 'Localize-and-Stitch', TMLR 2025 (arXiv 2408.13656); uiuctml/Localize-and-Stitch.",
    params=LocalizeStitchParams,
    combine=localize_combine,
    stats=localize_stats,
    check=lambda p, w: "masks" if p.localize == "mask" else None,
    elementwise=True,
)

SPECS = (SPARSE, LOCALIZE_STITCH)
