"""``multislerp``: barycentric interpolation of several models on the hypersphere (mergekit's rule).

The vectors are the task vectors (``space=delta``, a base given) or the checkpoints (``space=model``),
each flattened. With weights normalised to sum 1 (``normalize``), u_i = v_i / (|v_i| + eps), the
weighted mean m = sum_i w_i u_i is normalised, every u_i projected to the tangent space at m
(u_i - <u_i, m> m), the weighted tangent sum s mapped back (m cos|s| + s sin|s| / |s|, |s| + eps),
and scaled by the weighted mean norm sum_i w_i |v_i|. When |m| < eps two vectors fall back to the
weighted sum; more are an error.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge.context import TensorStats
from mergekit_dpt.merge.params import param
from mergekit_dpt.merge.spec import MethodSpec


@dataclass(frozen=True)
class MultiSlerpParams:
    normalize: bool = param(True, "divide the weights by their sum (mergekit normalize_weights)")
    eps: float = param(1e-8, "numerical floor of the norms (mergekit eps)", low=0)
    space: str = param("delta", "interpolate the task vectors (delta: a base is given) or the checkpoints (model)",
        choices=("delta", "model"))


def multislerp(vectors: Sequence[torch.Tensor], weights: Sequence[float], normalize: bool = True,
               eps: float = 1e-8, name: str = "") -> torch.Tensor:
    """The spherical barycentre of ``vectors`` (see the module docstring); the result has their shape."""
    shape = vectors[0].shape
    if len(vectors) == 1:
        return vectors[0].clone()
    flat = torch.stack([v.reshape(-1) for v in vectors])  # [models, n]
    w = torch.tensor(list(weights), dtype=flat.dtype, device=flat.device)
    if normalize:
        w = w / w.sum()
    norms = torch.linalg.vector_norm(flat, dim=-1, keepdim=True)
    units = flat / (norms + eps)
    mean = (units * w.view(-1, 1)).sum(0)
    mean_norm = float(torch.linalg.vector_norm(mean))
    if mean_norm < eps:
        if len(vectors) == 2:
            return (flat[0] * w[0] + flat[1] * w[1]).reshape(shape)
        raise ParameterError(f"multislerp: the weighted mean direction of tensor {name!r} is zero (antipodal "
                             f"inputs with balancing weights); choose other weights")
    mean = mean / mean_norm
    tangent = units - (units * mean).sum(-1, keepdim=True) * mean
    step = (tangent * w.view(-1, 1)).sum(0)
    length = float(torch.linalg.vector_norm(step)) + eps
    out = mean * math.cos(length) + step * (math.sin(length) / length)
    return (out * (norms.squeeze(-1) * w).sum()).reshape(shape)


def multislerp_combine(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
                       p: MultiSlerpParams, stats: TensorStats) -> torch.Tensor:
    if p.space == "delta" or base is None:
        return multislerp(deltas, weights, p.normalize, p.eps, stats.name)
    return multislerp([base + d for d in deltas], weights, p.normalize, p.eps, stats.name) - base


MULTISLERP = MethodSpec(
    name="multislerp",
    summary="Multi-SLERP: weighted barycentre of several models (or task vectors) on the hypersphere.",
    reference="Goddard, 'Multi-SLERP' (goddard.blog); mergekit 'multislerp'.",
    params=MultiSlerpParams,
    combine=multislerp_combine,
    needs_base=False,
)

SPECS = (MULTISLERP,)
