"""What a DPT training state holds, and the checks before a run continues from one.

A state (see :mod:`mergekit_dpt.dpt.state` for the file format) holds every copy's full state dict,
every mask, every optimiser and scheduler state, the allocator's hints, the log records, the step /
epoch / batch counters, and two RNG snapshots per rank: at the saved step, and at the start of its
epoch. Resuming restores the epoch snapshot, re-iterates the epoch's loaders past the batches already
used (so shuffling that draws from the global RNG repeats exactly), then restores the step snapshot:
the resumed run ends bit-identical to an uninterrupted one. A fingerprint (the options, the scope's
names and shapes, a SHA-256 of Theta_0's scope) must match the trainer that resumes.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import torch

from mergekit_dpt.dpt import distributed as ddp
from mergekit_dpt.dpt.masks import bits
from mergekit_dpt.errors import CheckpointError, ParameterError

if TYPE_CHECKING:
    from mergekit_dpt.dpt.trainer import DPTTrainer

STATE_VERSION = 1


def theta0_digest(anchors: Mapping[str, torch.Tensor]) -> str:
    """SHA-256 over the names and bytes of Theta_0's scoped tensors."""
    digest = hashlib.sha256()
    for name, tensor in anchors.items():
        digest.update(name.encode("utf-8"))
        digest.update(bits(tensor.detach()).contiguous().cpu().numpy().tobytes())
    return digest.hexdigest()


def fingerprint(trainer: DPTTrainer) -> dict[str, Any]:
    return {
        "config": trainer.cfg.to_json(),
        "scope": [[n, list(p.shape)] for n, p in trainer.copies[trainer.cfg.tasks[0]].scoped.items()],
        "theta0": theta0_digest(trainer.anchors),
    }


def state_tree(trainer: DPTTrainer, rng: list[Any], epoch_rng: list[Any]) -> dict[str, Any]:
    """The full training state of ``trainer`` (``rng`` and ``epoch_rng``: one entry per rank)."""
    copies = trainer.copies
    epoch, batch = trainer.epoch, trainer.batch
    if trainer.steps_per_epoch and batch >= trainer.steps_per_epoch:  # saved after an epoch's last step
        epoch, batch = epoch + 1, 0
    return {
        "version": STATE_VERSION,
        "step": trainer.step,
        "epoch": epoch,
        "batch": batch,
        "steps_per_epoch": trainer.steps_per_epoch,
        "schedule": trainer.schedule.to_json() if trainer.schedule else None,
        "fingerprint": fingerprint(trainer),
        "world_size": ddp.world_size(),
        "copies": {t: c.module.state_dict() for t, c in copies.items()},
        "masks": {t: dict(trainer.masks.masks[t]) for t in trainer.cfg.tasks},
        "optimizers": {t: c.optimizer.state_dict() for t, c in copies.items()},
        "schedulers": {t: c.scheduler.state_dict() if c.scheduler is not None else None for t, c in copies.items()},
        "hints": dict(trainer.allocator.hints),
        "log": list(trainer.log.records),
        "rng": rng,
        "epoch_rng": epoch_rng,
    }


def check_resumable(trainer: DPTTrainer, tree: Mapping[str, Any], path: str | os.PathLike[str]) -> None:
    """ParameterError / CheckpointError unless ``trainer`` can continue from ``tree``."""
    if tree.get("version") != STATE_VERSION:
        raise CheckpointError(f"{path}: DPT state version {tree.get('version')!r}, this toolkit reads {STATE_VERSION}")
    if trainer.step != 0:
        raise ParameterError("resume() must be called on a fresh trainer, before fit()")
    if int(tree["world_size"]) != ddp.world_size():
        raise ParameterError(
            f"{path} was written by a run on {tree['world_size']} processes; resume it on as many "
            f"(this run has {ddp.world_size()})"
        )
    saved, mine = tree["fingerprint"], fingerprint(trainer)
    for key, what in (("config", "options"), ("scope", "scope"), ("theta0", "starting weights (Theta_0)")):
        if saved[key] != mine[key]:
            raise ParameterError(
                f"{path} was written by a DPT run with other {what}; build the trainer with the same model, "
                f"tasks and options to resume it (saved: {_short(saved[key])}, now: {_short(mine[key])})"
            )


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 200 else text[:200] + "..."
