"""What a DPT training state holds, and the checks before a run continues from one.

A state (:class:`DPTState`; see :mod:`mergekit_dpt.dpt.state` for the file format) holds every copy's
full state dict, every mask, every optimiser and scheduler state, the allocator's hints, the log
records, the step / epoch / batch counters, and two RNG snapshots per rank: at the saved step, and at
the start of its epoch (:class:`mergekit_dpt.dpt.data.ResumableBatches` uses them to replay the
epoch's batches: the resumed run ends bit-identical to an uninterrupted one). A fingerprint (the
options, the scope's names and shapes, a SHA-256 of Theta_0's scope, the optimiser and scheduler
types) and every copy's and mask's tensor names and shapes must match the trainer that resumes;
otherwise the error names the file, says what differs and how to start afresh. Only a missing file
means a fresh start. This module knows the state, not the trainer: the trainer builds a
:class:`DPTState` of itself to save or to compare, and restores a checked one inside :func:`restoring`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from mergekit_dpt.dpt.copies import TaskCopy
from mergekit_dpt.dpt.masks import bits
from mergekit_dpt.dpt.state import RESTART_HINT, read_state, write_state
from mergekit_dpt.errors import CheckpointError, ParameterError, format_names

STATE_VERSION = 1
TREE_FIELDS: dict[str, type | tuple[type, ...]] = {
    "step": int, "epoch": int, "batch": int, "steps_per_epoch": int, "schedule": (dict, type(None)),
    "fingerprint": dict, "world_size": int, "copies": dict, "masks": dict, "optimizers": dict, "schedulers": dict,
    "hints": dict, "log": list, "rng": list, "epoch_rng": list,
}


@dataclass
class DPTState:
    """A DPT run's full training state (see the module docstring); tensors are not copied."""

    step: int  # steps done
    epoch: int  # the epoch of the next step
    batch: int  # batches of that epoch already used
    steps_per_epoch: int
    schedule: dict[str, Any] | None  # Schedule.to_json()
    fingerprint: dict[str, Any]  # see fingerprint()
    world_size: int
    copies: dict[str, Mapping[str, torch.Tensor]]  # task -> the copy's state dict
    masks: dict[str, Mapping[str, torch.Tensor]]  # task -> scoped name -> bool mask
    optimizers: dict[str, Any]  # task -> optimiser state dict
    schedulers: dict[str, Any]  # task -> scheduler state dict or None
    hints: dict[str, float]  # the allocator's hints
    log: list[Any]  # the log records so far
    rng: list[Any]  # per rank: the RNG state right after the saved step
    epoch_rng: list[Any]  # per rank: the RNG state when the saved step's epoch began

    def to_tree(self) -> dict[str, Any]:
        return {"version": STATE_VERSION, **{f.name: getattr(self, f.name) for f in dataclasses.fields(self)}}

    @classmethod
    def from_tree(cls, tree: Mapping[str, Any], path: str | os.PathLike[str]) -> DPTState:
        """The state of a tree read from ``path`` (CheckpointError naming it when damaged or foreign)."""
        check_tree(tree, path)
        return cls(**{key: tree[key] for key in TREE_FIELDS})


def write_dpt_state(path: str | os.PathLike[str], state: DPTState) -> None:
    """Write ``state`` to ``path`` atomically."""
    write_state(path, state.to_tree())


def read_dpt_state(path: str | os.PathLike[str]) -> DPTState:
    """The state saved at ``path``; CheckpointError naming it if it holds no usable DPT state."""
    return DPTState.from_tree(read_state(path), path)


def theta0_digest(anchors: Mapping[str, torch.Tensor]) -> str:
    """SHA-256 over the names and bytes of Theta_0's scoped tensors."""
    digest = hashlib.sha256()
    for name, tensor in anchors.items():
        digest.update(name.encode("utf-8"))
        digest.update(bits(tensor.detach()).contiguous().cpu().numpy().tobytes())
    return digest.hexdigest()


def fingerprint(config: dict[str, Any], copies: Mapping[str, TaskCopy], theta0: str) -> dict[str, Any]:
    """What a state must share with the trainer that resumes it (``theta0``: :func:`theta0_digest`)."""
    first = next(iter(copies.values()))
    return {
        "config": config,
        "scope": [[n, list(p.shape)] for n, p in first.scoped.items()],
        "theta0": theta0,
        "optimizers": {t: type(c.optimizer).__name__ for t, c in copies.items()},
        "schedulers": {t: type(c.scheduler).__name__ if c.scheduler is not None else None for t, c in copies.items()},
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


def check_resumable(saved: DPTState, mine: DPTState, path: str | os.PathLike[str]) -> None:
    """ParameterError / CheckpointError naming ``path`` and what differs, unless the trainer whose state
    is ``mine`` can continue from ``saved``."""
    if mine.step != 0:
        raise ParameterError("resume() must be called on a fresh trainer, before fit()")
    if saved.world_size != mine.world_size:
        raise ParameterError(
            f"{path} was written by a run on {saved.world_size} processes; resume it on as many "
            f"(this run has {mine.world_size}), or, {RESTART_HINT}"
        )
    was, now = saved.fingerprint, mine.fingerprint
    for key, what in (("config", "other options"), ("scope", "another scope (other parameter names or shapes)"),
                      ("theta0", "other starting weights (Theta_0)"), ("optimizers", "other optimisers"),
                      ("schedulers", "other LR schedulers")):
        if key in was and was[key] != now[key]:  # optimizers / schedulers: absent from older states
            raise ParameterError(
                f"{path} was written by a DPT run with {what}: {_differences(key, was[key], now[key])}; resume it "
                f"with the same model, tasks and options, or, {RESTART_HINT}"
            )
    _check_copies(saved, mine, path)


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


def check_schedule(saved: DPTState, schedule: dict[str, Any], spe: int, path: str | os.PathLike[str]) -> None:
    """ParameterError unless ``fit()`` was called with the schedule (epochs, steps per epoch) of the saved run."""
    was = {**(saved.schedule or {}), "steps_per_epoch": int(saved.steps_per_epoch)}
    now = {**schedule, "steps_per_epoch": spe}
    if was != now:
        raise ParameterError(
            f"{path} belongs to a run with another schedule: {_differences('schedule', was, now)}; call fit() "
            f"with the same epochs and loaders to resume it, or, {RESTART_HINT}"
        )


@contextmanager
def restoring(path: str | os.PathLike[str]) -> Iterator[None]:
    """Around copying a checked state into a trainer: a part that does not fit is a CheckpointError
    naming ``path`` (build a new trainer)."""
    try:
        yield
    except (RuntimeError, ValueError, KeyError, TypeError, IndexError, AttributeError) as exc:
        raise CheckpointError(f"{path}: damaged DPT state, cannot restore it ({type(exc).__name__}: "
                              f"{_short(str(exc))}); {RESTART_HINT}") from None


def _check_copies(saved: DPTState, mine: DPTState, path: str | os.PathLike[str]) -> None:
    """Every task's saved copy and mask have this trainer's tensor names and shapes (masks: bool)."""
    for task in mine.copies:
        for part, was_part, now_part in (("model copy", saved.copies.get(task), mine.copies[task]),
                                         ("mask", saved.masks.get(task), mine.masks[task])):
            if not isinstance(was_part, dict):
                raise CheckpointError(f"{path} holds no {part} of task {task!r}; {RESTART_HINT}")
            now = {n: list(t.shape) for n, t in now_part.items()}
            was = {str(n): list(t.shape) if isinstance(t, torch.Tensor) else None for n, t in was_part.items()}
            if was != now:
                raise ParameterError(f"{path} was written for another model: the {part} of task {task!r} differs "
                                     f"({_name_diff(was, now)}); resume it with the same model, or, {RESTART_HINT}")
            if part == "mask" and any(t.dtype != torch.bool for t in was_part.values()):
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
