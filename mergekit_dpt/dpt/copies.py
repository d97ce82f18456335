"""The N material copies: one deep copy of the user's module per task, with its optimiser.

The user's module is never modified: every copy is ``copy.deepcopy(model)`` moved to the training
device. With the ``shared`` outside-scope policy the out-of-scope parameters are one set of tensors
that every copy holds (passed through the deepcopy memo); with ``freeze`` they stop requiring grad in
the copies. With FSDP sharding (:mod:`mergekit_dpt.dpt.sharding`) each copy gets rank 0's weights and
is then wrapped by ``fully_shard``; its parameters are DTensors and the masks and anchors local shards.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from mergekit_dpt.dpt import distributed as ddp
from mergekit_dpt.dpt.config import DPTConfig
from mergekit_dpt.dpt.masks import MaskedParams, MaskSet
from mergekit_dpt.dpt.optim import OptimizerFactory, SchedulerFactory, build_optimizer
from mergekit_dpt.dpt.scope import Outside, ParamPlan
from mergekit_dpt.dpt.sharding import FSDP, check_layout, shard_module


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
    sharded: bool = False  # FSDP: gradients arrive averaged over the ranks (reduce-scatter)


def make_copies(
    model: nn.Module,
    plan: ParamPlan,
    cfg: DPTConfig,
    masks: MaskSet,
    anchors: Mapping[str, torch.Tensor],
    device: torch.device,
    optimizer: OptimizerFactory | None,
    scheduler: SchedulerFactory | None,
    sharding: FSDP | None = None,
) -> dict[str, TaskCopy]:
    """One :class:`TaskCopy` per task (see the module docstring)."""
    originals = dict(model.named_parameters())
    shared: dict[int, Any] = {}
    if cfg.outside is Outside.SHARED:
        for name in plan.outside:
            param = originals[name]
            shared[id(param)] = nn.Parameter(param.detach().clone(), requires_grad=True)
    copies = {}
    for task in cfg.tasks:
        module = copy.deepcopy(model, dict(shared)).to(device)
        if cfg.outside is Outside.FREEZE:  # before sharding: FSDP2 keeps requires_grad as it finds it
            frozen = dict(module.named_parameters())
            for name in plan.outside:
                frozen[name].requires_grad_(False)
        if sharding is not None:
            ddp.broadcast_module(module)
            shard_module(module, sharding)
        params = dict(module.named_parameters())
        if sharding is not None:
            for name in plan.scoped:
                check_layout(name, params[name], ddp.rank(), ddp.world_size())
        trainable = [p for p in module.parameters() if p.requires_grad]
        opt = build_optimizer(optimizer, trainable, task, cfg.lr[task])
        scoped = {name: params[name] for name in plan.scoped}
        masked = MaskedParams(scoped, anchors, masks.masks[task], masks.counts[task])
        sched = scheduler(opt, task) if scheduler is not None else None
        copies[task] = TaskCopy(task, module, scoped, trainable, opt, sched, masked, sharding is not None)
    return copies
