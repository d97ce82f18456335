"""Disjoint Parameter Training (DPT paper, Algorithm 1) for any ``nn.Module`` and any per-task losses.

Each task t trains its own copy f_t of the model, starting from Theta_0 (the model's weights when the
trainer is built; the model itself is never modified). Every step is :func:`mergekit_dpt.dpt.step.dpt_step`,
Algorithm 1 line by line: for each task in the step's order, the loss ``loss_t(f_t, batch_t)`` and its
gradient; while the masks grow, the top-K_t coordinates of the scope by |grad| that no task owns yet
join M_t for good (exact selection across the whole scope, ties broken by position) with zeroed
optimiser state; then an optimiser step confined to M_t: the gradient is zeroed outside M_t, and
afterwards every coordinate outside M_t is reset to Theta_0 bit for bit, so no optimiser state
(momentum, Adam moments, weight decay) can move it. Budgets, quotas, order and forced overlap:
:mod:`mergekit_dpt.dpt.allocation`; the scope and the out-of-scope policy: :mod:`mergekit_dpt.dpt.scope`.
``allocation="auto"`` picks the shares from a gradient probe at Theta_0 before the first step
(:mod:`mergekit_dpt.dpt.probe`). The trainer owns the bookkeeping around the step: batches and their
RNG snapshots (:class:`mergekit_dpt.dpt.data.ResumableBatches`), the saved state
(:class:`mergekit_dpt.dpt.resume.DPTState`), the log and the materials.

    trainer = DPTTrainer(model, {"plan": plan_loss, "pred": pred_loss}, scope=r"^encoder\\.",
                         lr={"plan": 5e-6, "pred": 2e-6})
    result = trainer.fit({"plan": plan_loader, "pred": pred_loader}, epochs=100)
    result.save("materials/")
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mergekit_dpt.dpt import distributed as ddp
from mergekit_dpt.dpt import sharded_state as sst
from mergekit_dpt.dpt import sharding as shd
from mergekit_dpt.dpt.allocation import Order, Schedule
from mergekit_dpt.dpt.config import DPTConfig
from mergekit_dpt.dpt.copies import TaskCopy, make_copies
from mergekit_dpt.dpt.data import Loaders, ResumableBatches, RNGSnapshots, as_feeds, count_steps, move_to
from mergekit_dpt.dpt.log import StepLog, progress_bar
from mergekit_dpt.dpt.masks import MaskSet
from mergekit_dpt.dpt.materials import DPTResult
from mergekit_dpt.dpt.optim import OptimizerFactory, SchedulerFactory
from mergekit_dpt.dpt.probe import AllocationProbe, probe_allocation
from mergekit_dpt.dpt.resume import (
    DPTState,
    check_resumable,
    check_schedule,
    check_state_options,
    fingerprint,
    restoring,
    theta0_digest,
    write_dpt_state,
)
from mergekit_dpt.dpt.scope import Outside, ScopeSpec, describe_scope, plan_params
from mergekit_dpt.dpt.state import capture_rng
from mergekit_dpt.dpt.step import LossFn, dpt_step
from mergekit_dpt.dpt.streamed import ShardedTensors
from mergekit_dpt.dpt.topk import Allocator, TopKAllocator
from mergekit_dpt.errors import ParameterError
from mergekit_dpt.groups import GroupRules


@dataclass(frozen=True)
class StepInfo:
    """What ``fit(on_step=...)`` receives after every step."""

    step: int  # steps completed
    epoch: int
    phase: str  # "growth" or "frozen" (of the step just done)
    losses: Mapping[str, float]
    new: Mapping[str, int]  # coordinates each task received at this step


class DPTTrainer:
    """Disjoint Parameter Training of ``model`` on ``tasks`` (see the module docstring).

    ``tasks`` maps task names to ``loss(model, batch) -> scalar tensor``; its order is the default
    allocation order. ``optimizer(params, task)`` builds each copy's optimiser (default: Adam with
    betas (0.9, 0.99), fused where available, and ``lr``, a float or a per-task mapping);
    ``scheduler(optimizer, task)`` an optional LR scheduler stepped once per training step.
    ``groups`` (``NAME=REGEX`` strings or :class:`GroupRules`) drive the per-group mask counts of the
    log and are stored in the materials. ``device`` defaults to the model's device.
    ``sharding``: ``"none"`` (every rank holds whole copies; data parallel under ``torchrun``) or
    ``"fsdp"`` / :class:`~mergekit_dpt.dpt.sharding.FSDP` (copies sharded by FSDP2, exact top-K
    across the shards; see :mod:`mergekit_dpt.dpt.sharding`).
    """

    def __init__(
        self,
        model: nn.Module,
        tasks: Mapping[str, LossFn],
        *,
        allocation: Mapping[str, float] | str | None = None,
        scope: ScopeSpec = None,
        outside: str | Outside = Outside.OWN,
        growth_fraction: float = 0.5,
        order: str | Order | Sequence[str] = Order.ALTERNATE,
        forced_overlap: float = 0.0,
        optimizer: OptimizerFactory | None = None,
        lr: float | Mapping[str, float] = 1e-4,
        scheduler: SchedulerFactory | None = None,
        max_grad_norm: float | None = None,
        groups: Sequence[str] | GroupRules | None = None,
        device: str | torch.device | None = None,
        seed: int | None = 0,
        train_mode: bool = True,
        progress: bool = True,
        log_path: str | os.PathLike[str] | None = None,
        log_every: int = 1,
        probe_batches: int = 8,
        sharding: str | shd.FSDP = "none",
    ) -> None:
        if not isinstance(model, nn.Module):
            raise ParameterError(f"DPTTrainer needs an nn.Module, got {type(model).__name__}")
        for name, fn in tasks.items():
            if not callable(fn):
                raise ParameterError(f"the loss of task {name!r} must be callable as loss(model, batch)")
        self.cfg = DPTConfig.build(
            list(tasks), allocation=allocation, growth_fraction=growth_fraction, order=order,
            forced_overlap=forced_overlap, outside=outside, lr=lr, max_grad_norm=max_grad_norm, seed=seed,
            train_mode=train_mode, log_every=log_every,
        )
        self.losses = dict(tasks)
        self.sharding = shd.parse_sharding(sharding)
        self.device = torch.device(device) if device is not None else _device_of(model)
        self.plan = plan_params(model, scope)
        self.scope_description = describe_scope(scope)
        self.rules = groups if isinstance(groups, GroupRules) or groups is None else GroupRules.from_strings(groups)
        self._build(model, optimizer, scheduler)
        self.log = StepLog(self.plan.scoped, self.rules, log_every, log_path)
        self.log.enabled = ddp.is_main()
        self.progress = progress and ddp.is_main()
        self.schedule: Schedule | None = None
        self.steps_per_epoch = 0
        self.step = 0
        self.batches = ResumableBatches()
        self._resumed: tuple[DPTState, str | os.PathLike[str]] | None = None  # the state resumed from, its file
        self.probe: AllocationProbe | None = None
        self.probe_batches = probe_batches
        self._shard_file: Path | None = None  # FSDP: this rank's state file of the last save / resume

    def _build(self, model: nn.Module, optimizer: OptimizerFactory | None, scheduler: SchedulerFactory | None) -> None:
        """Theta_0, the masks, the task copies (broadcast from rank 0) and the allocator."""
        params = dict(model.named_parameters())
        scoped = {n: params[n] for n in self.plan.scoped}
        self.allocator: Allocator
        if self.sharding is None:
            self.base = _snapshot(model)
            self.theta0 = theta0_digest({n: self.base[n] for n in self.plan.scoped})
            self.anchors = {n: self.base[n].to(self.device) for n in scoped}  # no copy on the CPU
        else:  # this rank's shards of Theta_0 (FSDP2's dim-0 layout, checked once the copies are sharded)
            self.base = shd.local_theta0(model, ddp.rank(), ddp.world_size(), ddp.comm_device(self.device))
            self.theta0 = ddp.gather_objects(theta0_digest(scoped) if ddp.is_main() else "")[0]  # rank 0's weights
            self.anchors = {n: self.base[n].to(self.device) for n in scoped}
        shapes = {n: self.anchors[n].shape for n in scoped}
        self.masks = MaskSet(self.cfg.tasks, shapes, self.device, sum(p.numel() for p in scoped.values()))
        self.copies: dict[str, TaskCopy] = make_copies(
            model, self.plan, self.cfg, self.masks, self.anchors, self.device, optimizer, scheduler, self.sharding,
            self.base,
        )
        if self.sharding is None:
            for c in self.copies.values():
                ddp.broadcast_module(c.module)
            self.allocator = TopKAllocator(self.plan.scoped, shapes, {n: params[n].dtype for n in self.plan.scoped})
        else:
            self.allocator = shd.ShardedAllocator(self.plan.scoped, shapes, self.device)

    # the public surface ---------------------------------------------------------------------------
    @property
    def models(self) -> dict[str, nn.Module]:
        """The task copies f_t (trained in place by :meth:`fit`)."""
        return {t: c.module for t, c in self.copies.items()}

    def fit(
        self,
        loaders: Loaders,
        epochs: int = 1,
        *,
        steps_per_epoch: int | None = None,
        state_path: str | os.PathLike[str] | None = None,
        state_every: int = 0,
        resume: bool = True,
        on_step: Callable[[StepInfo], None] | None = None,
    ) -> DPTResult:
        """Run DPT for ``epochs`` epochs and return the materials and masks.

        ``loaders``: ``task -> iterable of batches`` or one iterable serving every task. With
        ``state_path`` the full training state is written there atomically every ``state_every``
        steps and at the end; with ``resume`` (default) an existing state there is loaded first, so
        rerunning the same command after a crash continues where the last state left off.
        """
        if epochs < 1:
            raise ParameterError(f"epochs must be >= 1, got {epochs}")
        check_state_options(state_path, state_every)
        total = self._start(loaders, epochs, steps_per_epoch, state_path if resume else None)
        for c in self.copies.values():
            c.module.train(self.cfg.train_mode)
        with progress_bar(self.progress, total, self.step, "DPT") as bar:
            while self.step < total:
                info = self._train_step(self.batches.next())
                bar.step(info.phase, info.losses)
                if state_path is not None and state_every and self.step % state_every == 0:
                    self.save_state(state_path)
                if on_step is not None:
                    on_step(info)
        for c in self.copies.values():
            c.module.eval()
        if state_path is not None:
            self.save_state(state_path)
        return self.result()

    def _start(self, loaders: Loaders, epochs: int, steps_per_epoch: int | None,
               resume_from: str | os.PathLike[str] | None) -> int:
        """Before the first step of :meth:`fit`: the allocation probe, resuming, the schedule and the
        batches; returns the run's total steps."""
        feeds = as_feeds(loaders, self.cfg.tasks)
        spe = count_steps(feeds, steps_per_epoch)
        if self.cfg.auto_allocation and self.probe is None and self.step == 0:
            self._probe_allocation(feeds)
        if resume_from is not None and self.step == 0 and self._resumed is None and Path(resume_from).exists():
            self.resume(resume_from)
        self._adopt(Schedule.build(
            self.cfg.tasks, self.cfg.order, self.masks.scope_size, self.cfg.shares, epochs * spe,
            self.cfg.growth_fraction, self.cfg.forced_overlap,
        ), spe)
        self.batches.feed(feeds, spe)
        return epochs * spe

    def _probe_allocation(self, feeds: Mapping[str, Any]) -> None:
        """``allocation="auto"``: shares from a gradient probe at Theta_0 (deterministic, RNG-neutral)."""
        scoped = set(self.plan.scoped)
        first = self.copies[self.cfg.tasks[0]].module  # still at Theta_0: fit() has not stepped yet
        reduce = None if self.sharding is None else shd.collective(self.device).all_reduce
        self.probe = probe_allocation(first, self.losses, feeds, scope=lambda n: n in scoped, device=self.device,
                                      batches=self.probe_batches, reduce=reduce)
        self.cfg = replace(self.cfg, shares=self.probe.shares)

    def save_state(self, path: str | os.PathLike[str]) -> None:
        """Write every copy, mask, optimiser/scheduler state, RNG state and counter (rank 0 writes;
        under FSDP each rank its shard and rank 0 a manifest: :mod:`mergekit_dpt.dpt.sharded_state`)."""
        state = self._state(ddp.gather_objects(capture_rng()), ddp.gather_objects(self.batches.epoch_rng))
        if self.sharding is not None:
            written = sst.write_sharded(path, state, ddp.rank(), ddp.world_size(), ddp.barrier)
            sst.remove_previous(self._shard_file, written)
            self._shard_file = written
        elif ddp.is_main():
            write_dpt_state(path, state)
        ddp.barrier()

    def resume(self, path: str | os.PathLike[str]) -> int:
        """Load a state written by :meth:`save_state`; the next :meth:`fit` continues from it."""
        if self.sharding is None:
            saved, source = sst.read_unsharded(path), Path(path)
        else:
            saved, source = sst.read_shard(path, ddp.rank(), ddp.world_size())
        check_resumable(saved, self._state([], []), path)
        with restoring(source):
            for task, c in self.copies.items():
                if self.sharding is None:
                    c.module.load_state_dict(saved.copies[task])
                    c.optimizer.load_state_dict(saved.optimizers[task])
                else:
                    sst.load_local(c.module, c.optimizer, saved.copies[task], saved.optimizers[task])
                if c.scheduler is not None:
                    c.scheduler.load_state_dict(saved.schedulers[task])
            self.masks.load({t: {n: m.to(self.device) for n, m in saved.masks[t].items()} for t in self.cfg.tasks})
            if self.sharding is not None:
                shd.global_totals(self.masks, self.device)
                self._shard_file = source
            self.allocator.hints = {str(k): float(v) for k, v in saved.hints.items()}
            self.log.restore(saved.log)
            self.step = int(saved.step)
            me = ddp.rank()
            self.batches.resume_at(int(saved.epoch), int(saved.batch), RNGSnapshots(saved.epoch_rng[me], saved.rng[me]))
        self._resumed = (saved, path)
        return self.step

    def _state(self, rng: list[Any], epoch_rng: list[Any]) -> DPTState:
        """The training state as it is now (tensors not copied); ``rng``, ``epoch_rng``: one entry per rank."""
        epoch, batch = self.batches.position()
        copies = self.copies
        return DPTState(
            step=self.step, epoch=epoch, batch=batch, steps_per_epoch=self.steps_per_epoch,
            schedule=self.schedule.to_json() if self.schedule else None,
            fingerprint=fingerprint(self.cfg.to_json(), copies, self.theta0),
            world_size=ddp.world_size(),
            copies={t: sst.local_tree(c.module.state_dict()) for t, c in copies.items()},  # FSDP: local shards
            masks={t: dict(self.masks.masks[t]) for t in self.cfg.tasks},
            optimizers={t: sst.local_tree(c.optimizer.state_dict()) for t, c in copies.items()},
            schedulers={t: c.scheduler.state_dict() if c.scheduler is not None else None for t, c in copies.items()},
            hints=dict(self.allocator.hints), log=list(self.log.records), rng=rng, epoch_rng=epoch_rng,
        )

    def result(self) -> DPTResult:
        """The materials (full state dicts), masks, log and run record as they are now.

        Under FSDP the materials, masks and Theta_0 are :class:`~mergekit_dpt.dpt.streamed.ShardedTensors`:
        reading a tensor gathers it (a collective every rank must join, in the same order), and
        :meth:`DPTResult.save` streams them, so no rank ever holds a whole material.
        """
        first = self.copies[self.cfg.tasks[0]]
        base: Mapping[str, torch.Tensor]
        materials: dict[str, Mapping[str, torch.Tensor]]
        masks: dict[str, Mapping[str, torch.Tensor]]
        if self.sharding is None:
            base = self.base
            materials = {t: shd.gather_state(c.module) for t, c in self.copies.items()}
            masks = {t: shd.gather_masks(self.masks.masks[t], first.scoped) for t in self.cfg.tasks}
        else:
            base = ShardedTensors(self.base, first.module.state_dict())
            materials = {t: ShardedTensors(c.module.state_dict()) for t, c in self.copies.items()}
            masks = {t: ShardedTensors(self.masks.masks[t], first.scoped) for t in self.cfg.tasks}
        return DPTResult(
            tasks=self.cfg.tasks, base=base, materials=materials, masks=masks, models=self.models,
            aliases=self.plan.aliases, log=list(self.log.records), record=self.record(), rules=self.rules,
        )

    def record(self) -> dict[str, Any]:
        """The run's metadata record (written into every output file)."""
        return {
            "config": self.cfg.to_json(),
            "scope": self.scope_description,
            "scope_params": list(self.plan.scoped),
            "outside_params": list(self.plan.outside),
            "schedule": self.schedule.to_json() if self.schedule else None,
            "steps_per_epoch": self.steps_per_epoch,
            "steps_done": self.step,
            "mask_sizes": {t: self.masks.size(t) for t in self.cfg.tasks},
            "world_size": ddp.world_size(),
            "theta0_sha256": self.theta0,
            "allocation_probe": self.probe.to_json() if self.probe is not None else None,
        }

    # the loop -------------------------------------------------------------------------------------
    def _adopt(self, schedule: Schedule, spe: int) -> None:
        if self._resumed is not None:
            check_schedule(self._resumed[0], schedule.to_json(), spe, self._resumed[1])
        elif self.schedule is not None and (self.schedule.to_json(), self.steps_per_epoch) != (schedule.to_json(), spe):
            raise ParameterError(
                "this trainer already ran with another schedule (epochs or steps per epoch); masks and "
                "budgets belong to one schedule, so build a new DPTTrainer for another run"
            )
        elif self.step == 0 and self.cfg.seed is not None:
            torch.manual_seed(self.cfg.seed)
        self.schedule, self.steps_per_epoch = schedule, spe

    def _train_step(self, got: Mapping[str, Any]) -> StepInfo:
        schedule = self.schedule
        if schedule is None:
            raise RuntimeError("_train_step before fit() built a schedule")
        index = self.step
        batch = {task: move_to(got[task], self.device) for task in schedule.task_order(index)}
        raw = dpt_step(index, batch, self.copies, self.losses, schedule, self.masks, self.allocator,
                       self.cfg.max_grad_norm)
        losses = dict(zip(self.cfg.tasks, ddp.mean_over_ranks([raw[t] for t in self.cfg.tasks])))
        self.step += 1
        if self.step == schedule.growth_steps:
            self._check_budgets(schedule)
        new = {t: schedule.quota(t, index) for t in self.cfg.tasks}
        info = StepInfo(self.step, self.batches.epoch, schedule.phase(index), losses, new)
        if self.log.wants(self.step, schedule.growth_steps, schedule.total_steps):
            self.log.add(self._record(info))
        return info

    def _check_budgets(self, schedule: Schedule) -> None:
        for task in self.cfg.tasks:
            if self.masks.size(task) != schedule.budgets[task]:
                raise RuntimeError(f"task {task!r} owns {self.masks.size(task)} coordinates at the end of growth, "
                                   f"not its budget {schedule.budgets[task]}")

    def _record(self, info: StepInfo) -> dict[str, Any]:
        record: dict[str, Any] = {
            "step": info.step, "epoch": info.epoch, "phase": info.phase, "loss": dict(info.losses),
            "new": dict(info.new), "size": {t: self.masks.size(t) for t in self.cfg.tasks},
        }
        if info.phase == "growth":
            record["groups"] = {t: self.log.group_counts(self._counts(t)) for t in self.cfg.tasks}
        return record

    def _counts(self, task: str) -> dict[str, int]:
        """|M_t| per scoped tensor (summed over the shards under FSDP: a collective)."""
        counts = self.masks.counts[task]
        return dict(counts) if self.sharding is None else shd.global_counts(counts, self.device)


def _device_of(model: nn.Module) -> torch.device:
    for tensor in model.parameters():
        return tensor.device
    return torch.device("cpu")


def _snapshot(model: nn.Module) -> dict[str, torch.Tensor]:
    """Theta_0: a CPU copy of the full state dict (the same on every rank)."""
    base = {k: v.detach().to("cpu", copy=True) for k, v in model.state_dict().items()}
    if ddp.is_distributed():
        device = ddp.comm_device(_device_of(model))
        for tensor in base.values():
            moved = tensor.to(device)
            torch.distributed.broadcast(moved, src=0)
            tensor.copy_(moved.cpu())
    return base
