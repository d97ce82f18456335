"""The N material copies: one deep copy of the user's module per task, with its optimiser.

The user's module is never modified: every copy is ``copy.deepcopy(model)`` moved to the training
device. With the ``shared`` outside-scope policy the out-of-scope parameters are one set of tensors
that every copy holds (passed through the deepcopy memo); with ``freeze`` they stop requiring grad in
the copies. With FSDP sharding (:mod:`mergekit_dpt.dpt.sharding`) each copy gets rank 0's weights and
is then wrapped by ``fully_shard``; its parameters are DTensors and the masks and anchors local shards.
FSDP cannot shard one tensor inside several copies, so under ``shared`` each sharded copy holds its
own shards of the shared parameters and :meth:`TaskCopy.share` hands a task's values to the other
copies after its step: the same arithmetic as one shared tensor.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from mergekit_dpt.dpt import distributed as ddp
from mergekit_dpt.dpt.config import DPTConfig
from mergekit_dpt.dpt.masks import MaskedParams, MaskSet
from mergekit_dpt.dpt.optim import OptimizerFactory, SchedulerFactory, build_optimizer
from mergekit_dpt.dpt.scope import Outside, ParamPlan
from mergekit_dpt.dpt.sharding import FSDP, check_layout, local, shard_module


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
    peers: list[tuple[nn.Parameter, list[nn.Parameter]]] = field(default_factory=list)  # FSDP + shared
    coupled: bool = False  # outside="shared": its forward reads parameters the other copies' steps change

    @torch.no_grad()
    def share(self) -> None:
        """``outside="shared"`` under FSDP: the other copies take this copy's values of the shared
        parameters (local shards, bit for bit); nothing to do otherwise (one tensor is shared)."""
        for mine, twins in self.peers:
            for twin in twins:
                local(twin).copy_(local(mine))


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
    theta0: Mapping[str, torch.Tensor] | None = None,
) -> dict[str, TaskCopy]:
    """One :class:`TaskCopy` per task (see the module docstring); under ``sharding``, ``theta0`` holds
    this rank's shards of Theta_0 (:func:`mergekit_dpt.dpt.sharding.local_theta0`)."""
    originals = dict(model.named_parameters())
    shared: dict[int, Any] = {}
    if cfg.outside is Outside.SHARED and sharding is None:
        for name in plan.outside:
            param = originals[name]
            shared[id(param)] = nn.Parameter(param.detach().clone(), requires_grad=True)
    copies = {}
    for task in cfg.tasks:
        module = copy.deepcopy(model, dict(shared)) if sharding is None else _meta_copy(model)
        if cfg.outside is Outside.FREEZE:  # before sharding: FSDP2 keeps requires_grad as it finds it
            frozen = dict(module.named_parameters())
            for name in plan.outside:
                frozen[name].requires_grad_(False)
        if sharding is None:
            module.to(device)
        else:
            _shard_from_theta0(module, sharding, theta0 or {}, device)
        params = dict(module.named_parameters())
        trainable = [p for p in module.parameters() if p.requires_grad]
        opt = build_optimizer(optimizer, trainable, task, cfg.lr[task])
        scoped = {name: params[name] for name in plan.scoped}
        masked = MaskedParams(scoped, anchors, masks.masks[task], masks.counts[task])
        sched = scheduler(opt, task) if scheduler is not None else None
        copies[task] = TaskCopy(task, module, scoped, trainable, opt, sched, masked, sharding is not None,
                                coupled=cfg.outside is Outside.SHARED and bool(plan.outside))
    if cfg.outside is Outside.SHARED and sharding is not None:
        _link_shared(copies, plan.outside)
    return copies


def _meta_copy(model: nn.Module) -> nn.Module:
    """A deep copy of ``model`` whose parameters are meta tensors (no memory; flags kept)."""
    memo: dict[int, Any] = {id(p): nn.Parameter(torch.empty_like(p, device="meta"), requires_grad=p.requires_grad)
                            for p in model.parameters()}
    return copy.deepcopy(model, memo)


@torch.no_grad()
def _shard_from_theta0(module: nn.Module, options: FSDP, theta0: Mapping[str, torch.Tensor],
                       device: torch.device) -> None:
    """Wrap the meta copy with ``fully_shard``, allocate its local shards on ``device`` and fill them
    with this rank's Theta_0 (buffers too: rank 0's where Theta_0 has them), so no rank ever builds
    the whole copy."""
    buffers = {n: b.detach().to(device, copy=True) for n, b in module.named_buffers()}
    shard_module(module, options, device)
    module.to_empty(device=device)
    for name, param in module.named_parameters():
        check_layout(name, param, ddp.rank(), ddp.world_size())
        local(param).copy_(theta0[name])
    for name, buffer in module.named_buffers():
        buffer.copy_(theta0.get(name, buffers[name]))


def _link_shared(copies: Mapping[str, TaskCopy], names: tuple[str, ...]) -> None:
    """Under FSDP: each copy's shared parameters with their twins in the other copies."""
    params = {t: dict(c.module.named_parameters()) for t, c in copies.items()}
    for task, c in copies.items():
        c.peers = [(params[task][n], [params[u][n] for u in copies if u != task]) for n in names]
