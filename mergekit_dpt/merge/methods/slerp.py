"""``slerp``: spherical linear interpolation of two checkpoints, tensor by tensor (mergekit's rule).

Each tensor is flattened into one vector; with u0 = theta_0/|theta_0| and u1 = theta_1/|theta_1| (a
vector of norm <= 1e-8 is left unnormalised), dot = <u0, u1>. When |dot| > 0.9995 the two are
taken as colinear and the result is the linear interpolation (1 - t) theta_0 + t theta_1;
otherwise, with Omega = arccos(dot),

    slerp(t) = sin((1 - t) Omega) / sin(Omega) * theta_0 + sin(t Omega) / sin(Omega) * theta_1

applied to the unnormalised tensors (so norms are interpolated linearly-ish, directions on the
sphere). ``t = 0`` gives the base, ``t = 1`` the other model. The norms and the dot product are
accumulated in float64 (mergekit: numpy's pairwise float32 sum), the interpolation is float32.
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

DOT_THRESHOLD = 0.9995  # |cos| above this: colinear, interpolate linearly (mergekit's constant)
EPS = 1e-8  # vectors with a norm at most this are not normalised (mergekit's constant)


@dataclass(frozen=True)
class SlerpParams:
    t: float = param(0.5, "interpolation factor: 0 gives the base model, 1 the other one (mergekit requires it)")


CHUNK = 1 << 16  # entries per float64 partial sum (two 512 KiB buffers: cache-resident, reused)


def _gram64(a: torch.Tensor, b: torch.Tensor) -> tuple[float, float, float]:
    """(<a, a>, <b, b>, <a, b>) accumulated in float64, chunk by chunk: each chunk of a and b is widened
    once into reused buffers (a float32 dot over millions of entries loses digits; fresh float64 copies
    of whole tensors page-fault and dominate the merge)."""
    a, b = a.reshape(-1), b.reshape(-1)
    size = min(CHUNK, a.numel())
    wa, wb = torch.empty(size, dtype=torch.float64), torch.empty(size, dtype=torch.float64)
    aa = bb = ab = 0.0
    for i in range(0, a.numel(), CHUNK):
        n = min(CHUNK, a.numel() - i)
        x, y = wa[:n].copy_(a[i:i + n]), wb[:n].copy_(b[i:i + n])
        aa += float(torch.dot(x, x))
        bb += float(torch.dot(y, y))
        ab += float(torch.dot(x, y))
    return aa, bb, ab


def slerp_coefficients(t: float, v0: torch.Tensor, v1: torch.Tensor) -> tuple[float, float]:
    """(s0, s1) with slerp(t, v0, v1) = s0 v0 + s1 v1 (the colinear fallback gives 1 - t, t)."""
    aa, bb, dot = _gram64(v0, v1)
    n0, n1 = math.sqrt(aa), math.sqrt(bb)
    dot /= (n0 if n0 > EPS else 1.0) * (n1 if n1 > EPS else 1.0)
    if abs(dot) > DOT_THRESHOLD:
        return 1.0 - t, t
    omega = math.acos(dot)
    sin_omega = math.sin(omega)
    return math.sin(omega - omega * t) / sin_omega, math.sin(omega * t) / sin_omega


def slerp(t: float, v0: torch.Tensor, v1: torch.Tensor) -> torch.Tensor:
    """Spherical interpolation of two tensors of one shape (see the module docstring)."""
    s0, s1 = slerp_coefficients(t, v0, v1)
    return v0 * s0 + v1 * s1


def slerp_combine(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
                  p: SlerpParams, stats: TensorStats) -> torch.Tensor:
    """slerp(t, theta_0, theta_0 + tau) - theta_0 (the engine adds theta_0 back)."""
    if base is None or len(deltas) != 1:
        raise ParameterError(f"slerp interpolates between exactly two models, a base and one other "
                             f"(tensor {stats.name!r} got {len(deltas)} besides the base)")
    other = base + deltas[0]
    s0, s1 = slerp_coefficients(p.t, base, other)
    if s0 == 1 and s1 == 0:
        return torch.zeros_like(base)
    return other.mul_(s1).add_(base, alpha=s0 - 1)


def _validate(p: SlerpParams, weights: tuple[float, ...]) -> None:
    if len(weights) != 1:
        raise ParameterError(f"slerp interpolates between a base and exactly one other model, got {len(weights)} "
                             f"inputs besides the base")


SLERP = MethodSpec(
    name="slerp",
    summary="SLERP: spherical interpolation between the base and one other model, per tensor.",
    reference="Shoemake, 'Animating rotation with quaternion curves', SIGGRAPH 1985; mergekit 'slerp'.",
    params=SlerpParams,
    combine=slerp_combine,
    check=_validate,
)

SPECS = (SLERP,)
