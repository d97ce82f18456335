"""One step of Algorithm 1 of the DPT paper, to read beside it.

    for each task t in turn:
        L_t, grad = loss and gradient of f_t on its batch
        growth phase: among unassigned coordinates (M_1 = ... = M_N = 0) pick the top-K_t by |grad|;
                      M_t = 1 there, for good
        f_t <- f_t - eta * grad * M_t

The update is the task's optimiser step on ``grad * M_t``, followed by a reset of every coordinate
outside M_t to Theta_0 bit for bit (:class:`mergekit_dpt.dpt.masks.MaskedParams`), so no optimiser
state (momentum, Adam moments, weight decay) moves a coordinate the task does not own. A coordinate
joins M_t with zeroed optimiser state: what accumulated while it was outside the mask (L2 weight decay
inside Adam, for instance) cannot leak into its first updates. Everything around the step (the
schedule's K_t and order, batches, RNG, resume, logging) belongs to the trainer.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import nn

from mergekit_dpt.dpt import distributed as ddp
from mergekit_dpt.dpt.allocation import Schedule
from mergekit_dpt.dpt.copies import TaskCopy
from mergekit_dpt.dpt.masks import MaskSet, reset_optimizer_state
from mergekit_dpt.dpt.topk import Allocation, Allocator
from mergekit_dpt.errors import ParameterError

LossFn = Callable[[nn.Module, Any], torch.Tensor]


def dpt_step(
    index: int, batch: Mapping[str, Any], copies: Mapping[str, TaskCopy], losses: Mapping[str, LossFn],
    schedule: Schedule, masks: MaskSet, allocator: Allocator, max_grad_norm: float | None = None,
) -> dict[str, torch.Tensor]:
    """Step ``index`` of Algorithm 1 on ``batch`` (task -> batch); returns each task's loss L_t."""
    out: dict[str, torch.Tensor] = {}
    for task in schedule.task_order(index):  # for each task t in turn
        f = copies[task]
        f.optimizer.zero_grad(set_to_none=True)
        loss = checked_loss(task, losses[task](f.module, batch[task]))  # L_t on f_t
        loss.backward()  # grad of L_t
        if not f.sharded:  # FSDP's reduce-scatter already averaged them
            ddp.average_gradients(f.trainable)  # under torchrun: the mean over ranks, as DDP
        k = schedule.quota(task, index)  # K_t (0 in the frozen phase)
        if k:  # growth: M_t = 1 at the top-K_t unassigned coordinates by |grad|
            grads = {n: p.grad for n, p in f.scoped.items()}
            for joined in grow_mask(task, grads, k, schedule.overlap_quota(k), masks, allocator):
                for name, flat in joined.index.items():  # a coordinate joins M_t with fresh optimiser state
                    reset_optimizer_state(f.optimizer, f.scoped[name], flat)
        f.masked.mask_gradients()  # grad * M_t
        if max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(f.trainable, max_grad_norm)
        f.optimizer.step()  # f_t <- f_t - eta * (grad * M_t)
        if f.scheduler is not None:
            f.scheduler.step()
        f.masked.restore()  # outside M_t: Theta_0, bit for bit, whatever the optimiser did
        f.share()  # outside="shared" under FSDP: the other copies take f_t's shared parameters
        out[task] = loss.detach()
    return out


def grow_mask(
    task: str, grads: Mapping[str, torch.Tensor | None], k: int, forced: int, masks: MaskSet,
    allocator: Allocator,
) -> list[Allocation]:
    """Add the top-``k`` coordinates by |grad| to ``task``'s mask and return them.

    They are unassigned coordinates, except that up to ``forced`` of them (the forced-overlap variant)
    are chosen first among the coordinates other tasks own.
    """
    joined = []
    forced = min(forced, masks.owned_by_others_total(task))
    if forced:
        joined.append(allocator.select(grads, forced, masks.owned_by_others(task), f"{task}/overlap"))
        masks.add(task, joined[-1].index, fresh=False, total=joined[-1].count)
    rest = k - forced
    if rest > masks.unassigned_total():
        raise RuntimeError(f"task {task!r} needs {rest} coordinates but only {masks.unassigned_total()} are unassigned")
    joined.append(allocator.select(grads, rest, masks.unassigned(), task))
    masks.add(task, joined[-1].index, fresh=True, total=joined[-1].count)
    return joined


def checked_loss(task: str, loss: Any) -> torch.Tensor:
    """``loss`` when it is a scalar tensor that requires grad; ParameterError otherwise."""
    if not isinstance(loss, torch.Tensor) or loss.numel() != 1 or not loss.requires_grad:
        raise ParameterError(
            f"the loss of task {task!r} must return a scalar tensor that requires grad (computed from "
            f"the model it is given), got {type(loss).__name__}"
        )
    return loss
