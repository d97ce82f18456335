"""The N material copies: one deep copy of the user's module per task, with its optimiser.

The user's module is never modified: every copy is ``copy.deepcopy(model)`` moved to the training
device. With the ``shared`` outside-scope policy the out-of-scope parameters are one set of tensors
that every copy holds (passed through the deepcopy memo); with ``freeze`` they stop requiring grad in
the copies.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.torch_version import TorchVersion

from mergekit_dpt.dpt.config import DPTConfig
from mergekit_dpt.dpt.masks import MaskedParams, MaskSet
from mergekit_dpt.dpt.scope import Outside, ParamPlan
from mergekit_dpt.errors import ParameterError

OptimizerFactory = Callable[[list[nn.Parameter], str], torch.optim.Optimizer]
SchedulerFactory = Callable[[torch.optim.Optimizer, str], Any]


BETAS = (0.9, 0.99)  # the DPT paper's Adam betas


def adam(params: list[nn.Parameter], lr: float) -> torch.optim.Optimizer:
    """Adam with the paper's betas; the fused implementation where this torch build has one.

    Fused Adam is several times faster on CPU, and unlike the per-tensor implementation its cost does
    not grow with the zero second moments of coordinates a mask keeps still (``sqrt(0)`` takes a slow
    path in the vectorised CPU kernel).
    """
    if _fused_supported(params):
        return torch.optim.Adam(params, lr=lr, betas=BETAS, fused=True)
    return torch.optim.Adam(params, lr=lr, betas=BETAS)


def _fused_supported(params: list[nn.Parameter]) -> bool:
    devices = {p.device.type for p in params}
    if not params or not devices <= {"cpu", "cuda"} or not all(p.is_floating_point() for p in params):
        return False
    return "cpu" not in devices or TorchVersion(torch.__version__) >= "2.4"


def default_optimizer(lr: Mapping[str, float]) -> OptimizerFactory:
    """:func:`adam` with each task's learning rate."""

    def make(params: list[nn.Parameter], task: str) -> torch.optim.Optimizer:
        return adam(params, lr[task])

    return make


@dataclass
class TaskCopy:
    """One task's copy f_t of the model and what updates it."""

    task: str
    module: nn.Module
    scoped: dict[str, nn.Parameter]  # the DPT scope, by canonical name, in position order
    trainable: list[nn.Parameter]  # everything the optimiser updates
    optimizer: torch.optim.Optimizer
    scheduler: Any | None
    masked: MaskedParams


def make_copies(
    model: nn.Module,
    plan: ParamPlan,
    cfg: DPTConfig,
    masks: MaskSet,
    anchors: Mapping[str, torch.Tensor],
    device: torch.device,
    optimizer: OptimizerFactory | None,
    scheduler: SchedulerFactory | None,
) -> dict[str, TaskCopy]:
    """One :class:`TaskCopy` per task (see the module docstring)."""
    originals = dict(model.named_parameters())
    shared: dict[int, Any] = {}
    if cfg.outside is Outside.SHARED:
        for name in plan.outside:
            param = originals[name]
            shared[id(param)] = nn.Parameter(param.detach().clone(), requires_grad=True)
    make_opt = optimizer or default_optimizer(cfg.lr)
    copies = {}
    for task in cfg.tasks:
        module = copy.deepcopy(model, dict(shared)).to(device)
        params = dict(module.named_parameters())
        if cfg.outside is Outside.FREEZE:
            for name in plan.outside:
                params[name].requires_grad_(False)
        trainable = [p for p in module.parameters() if p.requires_grad]
        opt = make_opt(trainable, task)
        if not isinstance(opt, torch.optim.Optimizer):
            raise ParameterError(
                f"the optimizer factory returned {type(opt).__name__} for task {task!r}, not an Optimizer"
            )
        scoped = {name: params[name] for name in plan.scoped}
        masked = MaskedParams(scoped, anchors, masks.masks[task], masks.counts[task])
        sched = scheduler(opt, task) if scheduler is not None else None
        copies[task] = TaskCopy(task, module, scoped, trainable, opt, sched, masked)
    return copies
