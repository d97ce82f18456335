"""What a DPT training state holds, and the checks before a run continues from one.

A state (see :mod:`mergekit_dpt.dpt.state` for the file format) holds every copy's full state dict,
every mask, every optimiser and scheduler state, the allocator's hints, the log records, the step /
epoch / batch counters, and two RNG snapshots per rank: at the saved step, and at the start of its
epoch. Resuming restores the epoch snapshot, re-iterates the epoch's loaders past the batches already
used (so shuffling that draws from the global RNG repeats exactly), then restores the step snapshot:
the resumed run ends bit-identical to an uninterrupted one. A fingerprint (the options, the scope's
names and shapes, a SHA-256 of Theta_0's scope, the optimiser and scheduler types) and every copy's
and mask's tensor names and shapes must match the trainer that resumes; otherwise the error names the
file, says what differs and how to start afresh. Only a missing file means a fresh start.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from mergekit_dpt.dpt import distributed as ddp
from mergekit_dpt.dpt.masks import bits
from mergekit_dpt.dpt.state import RESTART_HINT
from mergekit_dpt.errors import CheckpointError, ParameterError, format_names

if TYPE_CHECKING:
    from mergekit_dpt.dpt.trainer import DPTTrainer

STATE_VERSION = 1
TREE_FIELDS: dict[str, type | tuple[type, ...]] = {
    "step": int, "epoch": int, "batch": int, "steps_per_epoch": int, "schedule": (dict, type(None)),
    "fingerprint": dict, "world_size": int, "copies": dict, "masks": dict, "optimizers": dict, "schedulers": dict,
    "hints": dict, "log": list, "rng": list, "epoch_rng": list,
}


def theta0_digest(anchors: Mapping[str, torch.Tensor]) -> str:
    """SHA-256 over the names and bytes of Theta_0's scoped tensors."""
    digest = hashlib.sha256()
    for name, tensor in anchors.items():
        digest.update(name.encode("utf-8"))
        digest.update(bits(tensor.detach()).contiguous().cpu().numpy().tobytes())
    return digest.hexdigest()


def fingerprint(trainer: DPTTrainer) -> dict[str, Any]:
    copies = trainer.copies
    return {
        "config": trainer.cfg.to_json(),
        "scope": [[n, list(p.shape)] for n, p in copies[trainer.cfg.tasks[0]].scoped.items()],
        "theta0": theta0_digest(trainer.anchors),
        "optimizers": {t: type(c.optimizer).__name__ for t, c in copies.items()},
        "schedulers": {t: type(c.scheduler).__name__ if c.scheduler is not None else None for t, c in copies.items()},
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


def check_state_options(state_path: str | os.PathLike[str] | None, state_every: int) -> None:
    """ParameterError for ``fit()``'s state options that would not do what they say."""
    if state_every < 0:
        raise ParameterError(f"state_every must be >= 0, got {state_every}")
    if state_every and state_path is None:
        raise ParameterError(f"state_every={state_every} needs a state_path to write the state to")
    if state_path is not None and Path(state_path).is_dir():
        example = Path(state_path) / "state.safetensors"
        raise ParameterError(f"state_path {state_path} is a folder; name the state file (e.g. {example})")


def check_resumable(trainer: DPTTrainer, tree: Mapping[str, Any], path: str | os.PathLike[str]) -> None:
    """ParameterError / CheckpointError naming ``path`` and what differs, unless ``trainer`` can continue
    from ``tree``."""
    check_tree(tree, path)
    if trainer.step != 0:
        raise ParameterError("resume() must be called on a fresh trainer, before fit()")
    if int(tree["world_size"]) != ddp.world_size():
        raise ParameterError(
            f"{path} was written by a run on {tree['world_size']} processes; resume it on as many "
            f"(this run has {ddp.world_size()}), or, {RESTART_HINT}"
        )
    saved, mine = tree["fingerprint"], fingerprint(trainer)
    for key, what in (("config", "other options"), ("scope", "another scope (other parameter names or shapes)"),
                      ("theta0", "other starting weights (Theta_0)"), ("optimizers", "other optimisers"),
                      ("schedulers", "other LR schedulers")):
        if key in saved and saved[key] != mine[key]:  # optimizers / schedulers: absent from older states
            raise ParameterError(
                f"{path} was written by a DPT run with {what}: {_differences(key, saved[key], mine[key])}; resume it "
                f"with the same model, tasks and options, or, {RESTART_HINT}"
            )
    _check_copies(trainer, tree, path)


def check_tree(tree: Mapping[str, Any], path: str | os.PathLike[str]) -> None:
    """CheckpointError unless ``tree`` has this version's entries, with the right types."""
    if tree.get("version") != STATE_VERSION:
        raise CheckpointError(f"{path}: DPT state version {tree.get('version')!r}, this toolkit reads "
                              f"{STATE_VERSION}; {RESTART_HINT}")
    for key, kind in TREE_FIELDS.items():
        if not isinstance(tree.get(key), kind) or (kind is int and isinstance(tree[key], bool)):
            raise CheckpointError(f"{path}: damaged DPT state: {key!r} is {type(tree.get(key)).__name__}, expected "
                                  f"{getattr(kind, '__name__', kind)}; {RESTART_HINT}")
    if not {"config", "scope", "theta0"} <= tree["fingerprint"].keys():
        raise CheckpointError(f"{path}: damaged DPT state: its fingerprint lacks config, scope or theta0; "
                              f"{RESTART_HINT}")
    ranks = tree["world_size"]
    for key in ("rng", "epoch_rng"):
        if len(tree[key]) != ranks or not all(r is None or isinstance(r, dict) for r in tree[key]):
            raise CheckpointError(f"{path}: damaged DPT state: {key!r} does not hold {ranks} RNG state(s); "
                                  f"{RESTART_HINT}")


def check_schedule(tree: Mapping[str, Any], schedule: dict[str, Any], spe: int, path: str | os.PathLike[str]) -> None:
    """ParameterError unless ``fit()`` was called with the schedule (epochs, steps per epoch) of the saved run."""
    saved = {**(tree["schedule"] or {}), "steps_per_epoch": int(tree["steps_per_epoch"])}
    mine = {**schedule, "steps_per_epoch": spe}
    if saved != mine:
        raise ParameterError(
            f"{path} belongs to a run with another schedule: {_differences('schedule', saved, mine)}; call fit() "
            f"with the same epochs and loaders to resume it, or, {RESTART_HINT}"
        )


def load_into(trainer: DPTTrainer, tree: Mapping[str, Any], path: str | os.PathLike[str]) -> None:
    """Copy a checked state into ``trainer`` (CheckpointError if a part does not fit: build a new trainer)."""
    try:
        for task, c in trainer.copies.items():
            c.module.load_state_dict(tree["copies"][task])
            c.optimizer.load_state_dict(tree["optimizers"][task])
            if c.scheduler is not None:
                c.scheduler.load_state_dict(tree["schedulers"][task])
        trainer.masks.load({t: {n: m.to(trainer.device) for n, m in tree["masks"][t].items()}
                            for t in trainer.cfg.tasks})
        trainer.allocator.hints = {str(k): float(v) for k, v in tree["hints"].items()}
        trainer.log.restore(tree["log"])
        trainer.step, trainer.epoch, trainer.batch = int(tree["step"]), int(tree["epoch"]), int(tree["batch"])
    except (RuntimeError, ValueError, KeyError, TypeError, IndexError, AttributeError) as exc:
        raise CheckpointError(f"{path}: damaged DPT state, cannot restore it ({type(exc).__name__}: "
                              f"{_short(str(exc))}); {RESTART_HINT}") from None


def _check_copies(trainer: DPTTrainer, tree: Mapping[str, Any], path: str | os.PathLike[str]) -> None:
    """Every task's saved copy and mask have this trainer's tensor names and shapes (masks: bool)."""
    for task, c in trainer.copies.items():
        for part, saved, mine in (("model copy", tree["copies"].get(task), c.module.state_dict()),
                                  ("mask", tree["masks"].get(task), trainer.masks.masks[task])):
            if not isinstance(saved, dict):
                raise CheckpointError(f"{path} holds no {part} of task {task!r}; {RESTART_HINT}")
            now = {n: list(t.shape) for n, t in mine.items()}
            was = {str(n): list(t.shape) if isinstance(t, torch.Tensor) else None for n, t in saved.items()}
            if was != now:
                raise ParameterError(f"{path} was written for another model: the {part} of task {task!r} differs "
                                     f"({_name_diff(was, now)}); resume it with the same model, or, {RESTART_HINT}")
            if part == "mask" and any(t.dtype != torch.bool for t in saved.values()):
                raise CheckpointError(f"{path}: damaged DPT state: a mask of task {task!r} is not bool; {RESTART_HINT}")


def _differences(key: str, saved: Any, mine: Any) -> str:
    if key == "scope":
        return _name_diff({n: s for n, s in saved}, {n: s for n, s in mine})
    if isinstance(saved, dict) and isinstance(mine, dict):
        keys = [k for k in dict.fromkeys([*saved, *mine]) if saved.get(k) != mine.get(k)]
        return ", ".join(f"{k} saved {_short(saved.get(k))}, now {_short(mine.get(k))}" for k in keys)
    return f"saved {_short(saved)}, now {_short(mine)}"


def _name_diff(saved: Mapping[str, Any], mine: Mapping[str, Any]) -> str:
    """What differs between two ``name -> shape`` maps: names only saved, only now, other shapes."""
    parts = []
    gone, new = [n for n in saved if n not in mine], [n for n in mine if n not in saved]
    if gone:
        parts.append(f"only in the state: {format_names(gone, 4)}")
    if new:
        parts.append(f"only in this model: {format_names(new, 4)}")
    shapes = [f"{n} saved {saved[n]}, now {mine[n]}" for n in saved if n in mine and saved[n] != mine[n]]
    if shapes:
        more = f" (and {len(shapes) - 4} more)" if len(shapes) > 4 else ""
        parts.append("other shapes: " + "; ".join(shapes[:4]) + more)
    return "; ".join(parts)


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 200 else text[:200] + "..."
