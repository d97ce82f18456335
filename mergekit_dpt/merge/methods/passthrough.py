"""``passthrough``: the base's tensor, optionally scaled (mergekit's passthrough, for frankenmerges).

A mergekit passthrough config stacks layer ranges of several models; the recipe reader turns it into
one renamed view of the inputs that serves as the base, so this method only copies it, times
``scale`` (mergekit's per-model ``scale``; 1 copies the values exactly).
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
class PassthroughParams:
    scale: float = param(1.0, "factor applied to the copied tensor (mergekit's per-model 'scale')")


def passthrough_combine(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
                        p: PassthroughParams, stats: TensorStats) -> torch.Tensor:
    """(scale - 1) theta_0: the engine adds theta_0 back, so the result is scale * theta_0."""
    if base is None:
        raise ParameterError("passthrough needs the base (the tensor to copy)")
    if p.scale == 1:
        return torch.zeros_like(base)
    return base * (p.scale - 1)


PASSTHROUGH = MethodSpec(
    name="passthrough",
    summary="Passthrough: copy the base's tensors (times scale); mergekit frankenmerges stack layer ranges.",
    reference="mergekit 'passthrough' (arcee-ai/mergekit).",
    params=PassthroughParams,
    combine=passthrough_combine,
    elementwise=True,
)

SPECS = (PASSTHROUGH,)
