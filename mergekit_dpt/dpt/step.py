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

Task t's line reads only f_t, M_t and what earlier tasks took, so :func:`dpt_step` takes every task's
gradient first, then every task's coordinates in one batch of requests (one host sync on a device),
then every update: the same numbers (the losses run in the same order, so do their random draws; an
optimiser that draws random numbers itself would see them after all the losses instead of between).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torch import nn

from mergekit_dpt.dpt import distributed as ddp
from mergekit_dpt.dpt.allocation import Schedule
from mergekit_dpt.dpt.copies import TaskCopy
from mergekit_dpt.dpt.masks import MaskSet, reset_optimizer_state
from mergekit_dpt.dpt.topk import Allocation, Allocator, Request
from mergekit_dpt.errors import ParameterError

LossFn = Callable[[nn.Module, Any], torch.Tensor]


def dpt_step(
    index: int, batch: Mapping[str, Any], copies: Mapping[str, TaskCopy], losses: Mapping[str, LossFn],
    schedule: Schedule, masks: MaskSet, allocator: Allocator, max_grad_norm: float | None = None,
) -> dict[str, torch.Tensor]:
    """Step ``index`` of Algorithm 1 on ``batch`` (task -> batch); returns each task's loss L_t.

    Within a step the copies are independent (f_t's loss reads only f_t), so every task's gradient
    is taken first, then every task's new coordinates in one batch of requests (on a device: one host
    sync for the whole step, :meth:`~mergekit_dpt.select.gather.TopKAllocator.select_all`), then
    every task's update: the same numbers as taking the three in turn per task. Under
    ``outside="shared"`` the next task's forward reads what this task's update changed, so there the
    tasks go in turn (one batch, one sync, per task).
    """
    order = schedule.task_order(index)
    out: dict[str, torch.Tensor] = {}
    turns = [(t,) for t in order] if any(copies[t].coupled for t in order) else [order]
    for tasks in turns:
        for task in tasks:  # for each task t in turn: L_t and its gradient on f_t
            out[task] = gradient(task, copies[task], losses[task], batch[task])
        grow_masks([(t, schedule.quota(t, index)) for t in tasks], copies, schedule, masks, allocator)
        for task in tasks:
            update(copies[task], max_grad_norm)
    return out


def gradient(task: str, f: TaskCopy, loss_fn: LossFn, batch: Any) -> torch.Tensor:
    """L_t on f_t and its gradient (under torchrun: averaged over the ranks); returns L_t, detached."""
    f.optimizer.zero_grad(set_to_none=True)
    loss = checked_loss(task, loss_fn(f.module, batch))
    loss.backward()
    if not f.sharded:  # FSDP's reduce-scatter already averaged them
        ddp.average_gradients(f.trainable)  # under torchrun: the mean over ranks, as DDP
    return loss.detach()


def update(f: TaskCopy, max_grad_norm: float | None) -> None:
    """f_t <- f_t - eta * (grad * M_t), then Theta_0 outside M_t, bit for bit."""
    f.masked.mask_gradients()  # grad * M_t
    if max_grad_norm is not None:
        torch.nn.utils.clip_grad_norm_(f.trainable, max_grad_norm)
    f.optimizer.step()
    if f.scheduler is not None:
        f.scheduler.step()
    f.masked.restore()  # outside M_t: Theta_0, bit for bit, whatever the optimiser did
    f.share()  # outside="shared" under FSDP: the other copies take f_t's shared parameters


def grow_masks(quotas: Sequence[tuple[str, int]], copies: Mapping[str, TaskCopy], schedule: Schedule,
               masks: MaskSet, allocator: Allocator) -> None:
    """Growth: M_t = 1 at the top-K_t unassigned coordinates by |grad| for each ``(t, K_t)`` in turn
    (with forced overlap, first up to ``overlap_quota(K_t)`` of them among other tasks' coordinates);
    each coordinate joins M_t with fresh optimiser state. One batch of requests to ``allocator``."""
    wanted = [(t, {n: p.grad for n, p in copies[t].scoped.items()}, k, schedule.overlap_quota(k))
              for t, k in quotas if k]

    def apply(req: Request, joined: Allocation) -> None:
        masks.add(req.owner, joined.index, fresh=req.fresh, total=joined.count)
        f = copies[req.owner]
        for name, flat in joined.index.items():  # a coordinate joins M_t with fresh optimiser state
            reset_optimizer_state(f.optimizer, f.scoped[name], flat)

    if wanted:
        allocator.select_all(mask_requests(wanted, masks), apply)


def mask_requests(wanted: Sequence[tuple[str, Mapping[str, torch.Tensor | None], int, int]],
                  masks: MaskSet) -> list[Request]:
    """The requests of a growth step: for each ``(task, grads, k, forced)`` in turn, up to ``forced``
    of the k among coordinates other tasks own (forced overlap), then the rest among unassigned ones;
    the counts follow the masks as the earlier requests will have left them."""
    assigned = masks.assigned_total
    sizes = {t: masks.size(t) for t in masks.tasks}
    requests = []
    for task, grads, k, forced in wanted:
        forced = min(forced, assigned - sizes[task])
        if forced:
            requests.append(Request(grads, forced, masks.owned_by_others(task), f"{task}/overlap", task, fresh=False))
        rest = k - forced
        if rest > masks.scope_size - assigned:
            raise RuntimeError(f"task {task!r} needs {rest} coordinates but only {masks.scope_size - assigned} "
                               "are unassigned")
        requests.append(Request(grads, rest, masks.unassigned(), task, task))
        sizes[task] += k
        assigned += rest
    return requests


def checked_loss(task: str, loss: Any) -> torch.Tensor:
    """``loss`` when it is a scalar tensor that requires grad; ParameterError otherwise."""
    if not isinstance(loss, torch.Tensor) or loss.numel() != 1 or not loss.requires_grad:
        raise ParameterError(
            f"the loss of task {task!r} must return a scalar tensor that requires grad (computed from "
            f"the model it is given), got {type(loss).__name__}"
        )
    return loss
