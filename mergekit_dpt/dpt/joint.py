"""Joint Reasoning (JR): fine-tune only the coordinates that no given mask covers.

In the DPT paper, after DPT and Sparse Merging, the merged model is fine-tuned with the joint
(game-theoretic) loss on the coordinates the sparse-merge masks left inactive, so the tasks' core
regions stay exactly as merged. :func:`joint_reasoning` does that for any module and loss: it trains a
copy of ``model`` (the given one is never modified) with ``joint_loss(model, batch)``; every coordinate
covered by one of ``masks`` stays bit-identical (same masked update as DPT, see
:class:`mergekit_dpt.dpt.masks.MaskedParams`); parameters outside ``scope`` are frozen.

``masks`` are mask files (paths), or mappings ``name -> bool tensor`` keyed by state_dict names (tied
weights under any alias), or a mapping ``task -> such a mapping`` (``DPTResult.masks``).

Under ``torchrun`` the gradients are averaged over the ranks (data parallel, as the trainer), or,
with ``sharding="fsdp"`` / :class:`~mergekit_dpt.dpt.FSDP`, the copy is sharded by FSDP2 and the
masks and Theta_0 anchors of the masked update live on the local shards: the same arithmetic as one
process on the global batches, up to the order of floating-point sums. The losses are the means over
the ranks; ``JointResult.state_dict()`` then gathers one tensor at a time (every rank must call it).
"""

from __future__ import annotations

import copy
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from mergekit_dpt.dpt import distributed as ddp
from mergekit_dpt.dpt.data import EpochBatches, as_feeds, count_steps, move_to, set_epoch
from mergekit_dpt.dpt.log import progress_bar
from mergekit_dpt.dpt.masks import MaskedParams, load_mask_file, union
from mergekit_dpt.dpt.optim import OptimizerFactory, build_optimizer
from mergekit_dpt.dpt.scope import ScopeSpec, plan_params
from mergekit_dpt.dpt.sharding import FSDP, check_layout, gather_state, local, local_rows, parse_sharding, shard_module
from mergekit_dpt.errors import KeyMismatchError, ParameterError, ShapeMismatchError, format_names

MaskInput = str | os.PathLike[str] | Mapping[str, torch.Tensor]
MasksArg = Sequence[MaskInput] | Mapping[str, Mapping[str, torch.Tensor]]


@dataclass
class JointResult:
    """The jointly fine-tuned copy and what was trained."""

    model: nn.Module
    trainable: int  # coordinates that could change
    covered: int  # coordinates kept bit-identical by the masks (in the scope)
    losses: list[float] = field(default_factory=list)  # the joint loss at every step (mean over the ranks)
    sharded: bool = False  # FSDP: state_dict() gathers (a collective)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The full state dict on the CPU (FSDP: gathered one tensor at a time; every rank must call it)."""
        if self.sharded:
            return gather_state(self.model)
        return {k: v.detach().cpu() for k, v in self.model.state_dict().items()}


def joint_reasoning(
    model: nn.Module,
    masks: MasksArg,
    joint_loss: Callable[[nn.Module, Any], torch.Tensor],
    loader: Any,
    *,
    epochs: int = 1,
    steps_per_epoch: int | None = None,
    scope: ScopeSpec = None,
    optimizer: OptimizerFactory | None = None,
    lr: float = 1e-5,
    max_grad_norm: float | None = None,
    device: str | torch.device | None = None,
    seed: int | None = 0,
    progress: bool = False,
    sharding: str | FSDP = "none",
) -> JointResult:
    """Fine-tune the coordinates of ``model`` that no mask covers (see the module docstring).

    ``optimizer(params, "joint")`` builds the optimiser (default: Adam with ``lr``).
    """
    if epochs < 1:
        raise ParameterError(f"epochs must be >= 1, got {epochs}")
    options = parse_sharding(sharding)
    target = torch.device(device) if device is not None else next(model.parameters()).device
    work = copy.deepcopy(model).to(target)
    masked, trainable, n_covered, n_trainable = _confine(work, _mask_list(masks), scope, options)
    opt = build_optimizer(optimizer, trainable, "joint", lr)
    if seed is not None:
        torch.manual_seed(seed)
    feeds = as_feeds(loader, ["joint"])
    spe = count_steps(feeds, steps_per_epoch)
    losses: list[float] = []
    work.train()
    with progress_bar(progress and ddp.is_main(), epochs * spe, 0, "joint reasoning") as bar:
        for epoch in range(epochs):
            set_epoch(feeds, epoch)
            batches = EpochBatches(feeds)
            for index in range(spe):
                batch = move_to(batches.next(index)["joint"], target)
                losses.append(_step(work, joint_loss, batch, opt, masked, trainable, max_grad_norm, options))
                bar.step("", {"joint": losses[-1]})
    work.eval()
    return JointResult(work, n_trainable, n_covered, losses, options is not None)


def _confine(
    work: nn.Module, masks: Sequence[Mapping[str, torch.Tensor]], scope: ScopeSpec, options: FSDP | None
) -> tuple[MaskedParams, list[nn.Parameter], int, int]:
    """Freeze what may not change in ``work`` (then shard it, with ``options``): ``(masked update,
    trainable, covered, trainable coords)``; the counts are over the whole model."""
    plan = plan_params(work, scope)
    params = dict(work.named_parameters())
    for name in plan.outside:
        params[name].requires_grad_(False)
    covered = _covered(masks, work, plan.scoped)
    free = {n: ~covered[n] for n in plan.scoped if n in covered}
    for name, mask in free.items():
        if not bool(mask.any()):
            params[name].requires_grad_(False)  # fully covered: never touched (FSDP2 keeps the flag)
    partial = {n: m for n, m in free.items() if params[n].requires_grad}
    n_trainable = sum(p.numel() for p in params.values() if p.requires_grad) - \
        sum(int(torch.count_nonzero(~m)) for m in partial.values())
    n_covered = sum(int(torch.count_nonzero(covered[n])) for n in plan.scoped if n in covered)
    if options is not None:  # from here on: local shards (rank 0's weights; FSDP2's dim-0 layout)
        ddp.broadcast_module(work)
        shard_module(work, options)
        params = dict(work.named_parameters())
        partial = {n: _local_mask(n, m, params[n]) for n, m in partial.items()}
    device = next(work.parameters()).device
    partial = {n: m.to(device) for n, m in partial.items()}
    masked = MaskedParams(
        {n: params[n] for n in partial}, {n: local(params[n]).detach().clone() for n in partial}, partial,
        {n: int(torch.count_nonzero(m)) for n, m in partial.items()},
    )
    trainable = [p for p in work.parameters() if p.requires_grad]
    if not trainable:
        raise ParameterError("the masks cover every coordinate of the scope; joint reasoning has nothing to train")
    return masked, trainable, n_covered, n_trainable


def _local_mask(name: str, mask: torch.Tensor, param: torch.Tensor) -> torch.Tensor:
    """This rank's shard of a whole mask, laid out like the sharded ``param``."""
    check_layout(name, param, ddp.rank(), ddp.world_size())
    return local_rows(mask, ddp.rank(), ddp.world_size())


def _step(
    work: nn.Module,
    loss_fn: Callable[[nn.Module, Any], torch.Tensor],
    batch: Any,
    opt: torch.optim.Optimizer,
    masked: MaskedParams,
    trainable: list[nn.Parameter],
    max_grad_norm: float | None,
    options: FSDP | None,
) -> float:
    opt.zero_grad(set_to_none=True)
    loss = loss_fn(work, batch)
    loss.backward()
    if options is None:  # FSDP's reduce-scatter already averaged them
        ddp.average_gradients(trainable)
    masked.mask_gradients()
    if max_grad_norm is not None:
        torch.nn.utils.clip_grad_norm_(trainable, max_grad_norm)
    opt.step()
    masked.restore()
    return ddp.mean_over_ranks([loss.detach()])[0]


def _mask_list(masks: MasksArg) -> list[Mapping[str, torch.Tensor]]:
    if isinstance(masks, Mapping):
        values = list(masks.values())
        if values and all(isinstance(v, Mapping) for v in values):
            return values  # task -> mask
        return [masks]  # type: ignore[list-item]
    out: list[Mapping[str, torch.Tensor]] = []
    for item in masks:
        out.append(load_mask_file(item) if isinstance(item, (str, os.PathLike)) else item)
    return out


def _covered(
    masks: Sequence[Mapping[str, torch.Tensor]], model: nn.Module, scoped: Sequence[str]
) -> dict[str, torch.Tensor]:
    """The union of ``masks`` keyed by canonical parameter names (aliases resolved, names checked)."""
    canonical: dict[int, str] = {}
    name_of: dict[str, str] = {}
    for name, param in model.named_parameters(remove_duplicate=False):
        name_of[name] = canonical.setdefault(id(param), name)
    params = dict(model.named_parameters())
    unknown = sorted({k for m in masks for k in m if k not in name_of})
    if unknown:
        raise KeyMismatchError(
            f"masks name tensors that are not parameters of the model: {format_names(unknown)}; "
            "were the masks written for another architecture?", unexpected=unknown,
        )
    renamed = []
    for mask in masks:
        local: dict[str, torch.Tensor] = {}
        for key, value in mask.items():
            name = name_of[key]
            if tuple(value.shape) != tuple(params[name].shape):
                raise ShapeMismatchError(
                    f"mask {key!r} has shape {list(value.shape)} but the parameter has {list(params[name].shape)}"
                )
            local[name] = local[name] | value.bool() if name in local else value.bool()
        renamed.append(local)
    return {n: m for n, m in union(renamed).items() if n in set(scoped)}
