"""Joint Reasoning (JR): fine-tune only the coordinates that no given mask covers.

In the DPT paper, after DPT and Sparse Merging, the merged model is fine-tuned with the joint
(game-theoretic) loss on the coordinates the sparse-merge masks left inactive, so the tasks' core
regions stay exactly as merged. :func:`joint_reasoning` does that for any module and loss: it trains a
copy of ``model`` (the given one is never modified) with ``joint_loss(model, batch)``; every coordinate
covered by one of ``masks`` stays bit-identical (same masked update as DPT, see
:class:`mergekit_dpt.dpt.masks.MaskedParams`); parameters outside ``scope`` are frozen.

``masks`` are mask files (paths), or mappings ``name -> bool tensor`` keyed by state_dict names (tied
weights under any alias), or a mapping ``task -> such a mapping`` (``DPTResult.masks``).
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
from mergekit_dpt.errors import KeyMismatchError, ParameterError, ShapeMismatchError, format_names

MaskInput = str | os.PathLike[str] | Mapping[str, torch.Tensor]
MasksArg = Sequence[MaskInput] | Mapping[str, Mapping[str, torch.Tensor]]


@dataclass
class JointResult:
    """The jointly fine-tuned copy and what was trained."""

    model: nn.Module
    trainable: int  # coordinates that could change
    covered: int  # coordinates kept bit-identical by the masks (in the scope)
    losses: list[float] = field(default_factory=list)  # the joint loss at every step

    def state_dict(self) -> dict[str, torch.Tensor]:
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
) -> JointResult:
    """Fine-tune the coordinates of ``model`` that no mask covers (see the module docstring).

    ``optimizer(params, "joint")`` builds the optimiser (default: Adam with ``lr``).
    """
    if epochs < 1:
        raise ParameterError(f"epochs must be >= 1, got {epochs}")
    target = torch.device(device) if device is not None else next(model.parameters()).device
    work = copy.deepcopy(model).to(target)
    masked, trainable, n_covered, n_trainable = _confine(work, _mask_list(masks), scope)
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
                losses.append(_step(work, joint_loss, batch, opt, masked, trainable, max_grad_norm))
                bar.step("", {"joint": losses[-1]})
    work.eval()
    return JointResult(work, n_trainable, n_covered, losses)


def _confine(
    work: nn.Module, masks: Sequence[Mapping[str, torch.Tensor]], scope: ScopeSpec
) -> tuple[MaskedParams, list[nn.Parameter], int, int]:
    """Freeze what may not change in ``work``: ``(masked update, trainable, covered, trainable coords)``."""
    plan = plan_params(work, scope)
    params = dict(work.named_parameters())
    for name in plan.outside:
        params[name].requires_grad_(False)
    covered = _covered(masks, work, plan.scoped)
    device = next(work.parameters()).device
    free = {n: ~covered[n].to(device) for n in plan.scoped if n in covered}
    for name, mask in free.items():
        if not bool(mask.any()):
            params[name].requires_grad_(False)  # fully covered: never touched
    partial = {n: m for n, m in free.items() if params[n].requires_grad}
    masked = MaskedParams(
        {n: params[n] for n in partial}, {n: params[n].detach().clone() for n in partial}, partial,
        {n: int(torch.count_nonzero(m)) for n, m in partial.items()},
    )
    trainable = [p for p in work.parameters() if p.requires_grad]
    if not trainable:
        raise ParameterError("the masks cover every coordinate of the scope; joint reasoning has nothing to train")
    n_covered = sum(int(torch.count_nonzero(covered[n])) for n in plan.scoped if n in covered)
    n_trainable = sum(p.numel() for p in trainable) - sum(int(torch.count_nonzero(~m)) for m in partial.values())
    return masked, trainable, n_covered, n_trainable


def _step(
    work: nn.Module,
    loss_fn: Callable[[nn.Module, Any], torch.Tensor],
    batch: Any,
    opt: torch.optim.Optimizer,
    masked: MaskedParams,
    trainable: list[nn.Parameter],
    max_grad_norm: float | None,
) -> float:
    opt.zero_grad(set_to_none=True)
    loss = loss_fn(work, batch)
    loss.backward()
    ddp.average_gradients(trainable)
    masked.mask_gradients()
    if max_grad_norm is not None:
        torch.nn.utils.clip_grad_norm_(trainable, max_grad_norm)
    opt.step()
    masked.restore()
    return float(loss.detach())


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
