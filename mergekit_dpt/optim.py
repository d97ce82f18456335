"""The optimiser every training loop of the toolkit uses by default."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torch.torch_version import TorchVersion

BETAS = (0.9, 0.99)  # the DPT paper's Adam betas


def adam(params: Sequence[nn.Parameter], lr: float, betas: tuple[float, float] = BETAS) -> torch.optim.Optimizer:
    """Adam, fused where this torch build has a fused kernel for the parameters' device.

    Fused Adam is several times faster on CPU, and unlike the per-tensor implementation its cost does
    not grow with the zero second moments of coordinates a mask keeps still (``sqrt(0)`` takes a slow
    path in the vectorised CPU kernel).
    """
    params = list(params)
    if fused_supported(params):
        return torch.optim.Adam(params, lr=lr, betas=betas, fused=True)
    return torch.optim.Adam(params, lr=lr, betas=betas)


def fused_supported(params: Sequence[nn.Parameter]) -> bool:
    devices = {p.device.type for p in params}
    if not params or not devices <= {"cpu", "cuda"} or not all(p.is_floating_point() for p in params):
        return False
    return "cpu" not in devices or TorchVersion(torch.__version__) >= "2.4"
