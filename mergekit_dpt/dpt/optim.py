"""The one optimiser-factory signature of DPT training: ``optimizer(params, name) -> Optimizer``.

``params`` are the parameters the optimiser updates; ``name`` says which model they belong to: the
task of a :class:`~mergekit_dpt.dpt.DPTTrainer` copy, ``"joint"`` in
:func:`~mergekit_dpt.dpt.joint_reasoning`, ``"mtl"`` in :func:`~mergekit_dpt.dpt.mtl_train`. Without a
factory every loop uses :func:`mergekit_dpt.optim.adam` (the DPT paper's betas, fused where available).
A scheduler factory is ``scheduler(optimizer, name)``, stepped once per training step.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.optim import adam

OptimizerFactory = Callable[[list[nn.Parameter], str], torch.optim.Optimizer]
SchedulerFactory = Callable[[torch.optim.Optimizer, str], Any]


def build_optimizer(
    factory: OptimizerFactory | None, params: list[nn.Parameter], name: str, lr: float
) -> torch.optim.Optimizer:
    """``factory(params, name)``, or Adam with ``lr`` without a factory; ParameterError unless an Optimizer."""
    opt = adam(params, lr) if factory is None else factory(params, name)
    if not isinstance(opt, torch.optim.Optimizer):
        raise ParameterError(f"the optimizer factory returned {type(opt).__name__} for {name!r}, not an Optimizer")
    return opt
