"""``nuslerp``: mergekit's row-wise (or flattened) SLERP of two models, t from their weights.

With weights w_0, w_1 the factor is t = w_1 / (w_0 + w_1) (0.5 when the weights sum to about 0).
The two vectors are the task vectors (``space=delta``, when a base is given) or the checkpoints
(``space=model``). Each row (the last dimension; ``row_wise`` uses the columns; ``flatten`` the whole
tensor as one vector) is interpolated on the sphere: u = v / max(|v|, 1e-7), c = clamp(<u0, u1>, -1,
1), Omega = arccos(c), result (sin((1 - t) Omega) v0 + sin(t Omega) v1) / sin Omega; rows with
1 - c^2 <= 1e-16 are interpolated linearly (mergekit 0.1.5's rule).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge.context import TensorStats
from mergekit_dpt.merge.params import param
from mergekit_dpt.merge.spec import MethodSpec


@dataclass(frozen=True)
class NuSlerpParams:
    row_wise: bool = param(False, "interpolate the columns instead of the rows (mergekit nuslerp_row_wise)")
    flatten: bool = param(True, "interpolate the whole tensor as one vector (mergekit nuslerp_flatten)")
    space: str = param("delta", "interpolate the task vectors (delta: a base is given) or the checkpoints (model)",
        choices=("delta", "model"))


def nuslerp(t: float, v0: torch.Tensor, v1: torch.Tensor, row_wise: bool = False,
            flatten: bool = True) -> torch.Tensor:
    """Spherical interpolation row by row (see the module docstring); the result has v0's shape."""
    shape = v0.shape
    if flatten:
        v0, v1 = v0.reshape(-1), v1.reshape(-1)
    elif row_wise:
        v0, v1 = v0.transpose(0, -1), v1.transpose(0, -1)
    u0 = v0 / torch.linalg.vector_norm(v0, dim=-1, keepdim=True).clamp(min=1e-7)
    u1 = v1 / torch.linalg.vector_norm(v1, dim=-1, keepdim=True).clamp(min=1e-7)
    cos = (u0 * u1).sum(dim=-1, keepdim=True).clamp(-1, 1)
    colinear = (1 - cos.square()) <= 1e-16
    omega = torch.acos(torch.where(colinear, 0, cos))
    out = (torch.sin((1 - t) * omega) * v0 + torch.sin(t * omega) * v1) / torch.sin(omega)
    out = torch.where(colinear, (1 - t) * v0 + t * v1, out)
    if row_wise and not flatten:
        out = out.transpose(0, -1)
    return out.reshape(shape)


def nuslerp_factor(weights: Sequence[float]) -> float:
    total = sum(weights)
    return 0.5 if abs(total) < 1e-6 else weights[1] / total


def nuslerp_combine(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
                    p: NuSlerpParams, stats: TensorStats) -> torch.Tensor:
    if len(deltas) != 2 or base is None:
        raise ParameterError(f"nuslerp merges exactly two models (tensor {stats.name!r} got {len(deltas)})")
    t = nuslerp_factor(weights)
    if p.space == "delta":
        return nuslerp(t, deltas[0], deltas[1], p.row_wise, p.flatten)
    return nuslerp(t, base + deltas[0], base + deltas[1], p.row_wise, p.flatten) - base


def _validate(p: NuSlerpParams, weights: tuple[float, ...]) -> None:
    if len(weights) != 2:
        raise ParameterError(f"nuslerp merges exactly two models (besides an optional base), got {len(weights)}")


NUSLERP = MethodSpec(
    name="nuslerp",
    summary="NuSLERP: SLERP of two models (or their task vectors) per row or flattened, t = w1 / (w0 + w1).",
    reference="mergekit 'nuslerp' (arcee-ai/mergekit, merge_methods/nuslerp.py).",
    params=NuSlerpParams,
    combine=nuslerp_combine,
    needs_base=False,
    check=_validate,
)

SPECS = (NUSLERP,)
