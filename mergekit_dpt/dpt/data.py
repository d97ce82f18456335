"""Feeding batches to tasks: per-task loaders or one loader for every task, epochs, devices.

``loaders`` is either a mapping ``task -> iterable of batches`` or one iterable whose every batch
serves every task. An epoch is ``steps_per_epoch`` steps (default: the length of the shortest loader);
each epoch re-iterates every loader after calling ``set_epoch(epoch)`` on it and on its ``sampler``
when they have one (``DistributedSampler``, the motion loaders), so shuffling can be seeded per epoch.
:class:`ResumableBatches` hands out the batches of a whole run, step after step, and can start again
at any saved step with the same batches and the same RNG state as the uninterrupted run.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from mergekit_dpt.dpt.state import capture_rng, restore_rng
from mergekit_dpt.errors import ParameterError

Loaders = Mapping[str, Iterable[Any]] | Iterable[Any]


def as_feeds(loaders: Loaders, tasks: Sequence[str]) -> dict[str, Iterable[Any]]:
    """``task -> loader``; one loader shared by every task appears under every task."""
    if isinstance(loaders, Mapping):
        unknown = sorted(set(loaders) - set(tasks))
        missing = [t for t in tasks if t not in loaders]
        if unknown or missing:
            raise ParameterError(
                f"loaders must map every task to a loader: missing {missing}, unknown {unknown}; "
                "or pass one loader that serves every task"
            )
        return {t: loaders[t] for t in tasks}
    if not isinstance(loaders, Iterable):
        raise ParameterError(f"loaders must be an iterable of batches or a mapping task -> loader, got {loaders!r}")
    return dict.fromkeys(tasks, loaders)


def count_steps(feeds: Mapping[str, Iterable[Any]], steps_per_epoch: int | None) -> int:
    """Steps per epoch: as given, else the length of the shortest loader."""
    if steps_per_epoch is not None:
        if steps_per_epoch < 1:
            raise ParameterError(f"steps_per_epoch must be >= 1, got {steps_per_epoch}")
        return steps_per_epoch
    lengths = []
    for task, loader in feeds.items():
        try:
            lengths.append(len(loader))  # type: ignore[arg-type]
        except TypeError:
            raise ParameterError(
                f"the loader of task {task!r} has no len(); pass steps_per_epoch= to fit()"
            ) from None
    steps = min(lengths)
    if steps < 1:
        raise ParameterError("a loader is empty; every task needs at least one batch per epoch")
    return steps


def set_epoch(feeds: Mapping[str, Iterable[Any]], epoch: int) -> None:
    """Call ``set_epoch(epoch)`` once on every loader, sampler and batch sampler that has one."""
    seen: set[int] = set()
    for loader in feeds.values():
        for target in (loader, getattr(loader, "sampler", None), getattr(loader, "batch_sampler", None)):
            method = getattr(target, "set_epoch", None)
            if target is not None and id(target) not in seen and callable(method):
                seen.add(id(target))
                method(epoch)


class EpochBatches:
    """One epoch of batches: ``next()`` gives ``task -> batch`` (a shared loader is read once)."""

    def __init__(self, feeds: Mapping[str, Iterable[Any]]) -> None:
        self._iters: dict[int, Iterator[Any]] = {}
        self._of: dict[str, int] = {}
        for task, loader in feeds.items():
            key = id(loader)
            if key not in self._iters:
                self._iters[key] = iter(loader)
            self._of[task] = key

    def next(self, step_in_epoch: int) -> dict[str, Any]:
        got: dict[int, Any] = {}
        for key, it in self._iters.items():
            try:
                got[key] = next(it)
            except StopIteration:
                raise ParameterError(
                    f"a loader ran out after {step_in_epoch} batches; steps_per_epoch exceeds its length"
                ) from None
        return {task: got[key] for task, key in self._of.items()}


@dataclass(frozen=True)
class RNGSnapshots:
    """The two RNG states of one process that a saved step needs (see :class:`ResumableBatches`)."""

    epoch: Any  # when the epoch of the saved step began (before its loaders were iterated)
    step: Any  # right after the saved step


class ResumableBatches:
    """Every step's ``task -> batch``, epoch after epoch, resumable at any step bit for bit.

    Each epoch starts by recording the global RNG state (:attr:`epoch_rng`), calling ``set_epoch`` and
    iterating the loaders anew. A state saved after a step stores :meth:`position` and, per process,
    :attr:`epoch_rng` and the RNG state of that moment. :meth:`resume_at` with them makes the next
    :meth:`next` restore the epoch's RNG state, iterate the epoch's loaders past the batches already
    used (so shuffling that draws from the global RNG repeats exactly), then restore the step's RNG
    state: the run continues as if it had never stopped.
    """

    def __init__(self) -> None:
        self.epoch = 0
        self.batch = 0  # batches of this epoch handed out
        self.epoch_rng: Any = None  # the RNG state when this epoch began (None before the first)
        self._pending: RNGSnapshots | None = None  # set by resume_at, used by the next next()
        self._feeds: Mapping[str, Iterable[Any]] = {}
        self._steps_per_epoch = 0
        self._current: EpochBatches | None = None

    def feed(self, feeds: Mapping[str, Iterable[Any]], steps_per_epoch: int) -> None:
        """Read from ``feeds`` from now on (the current epoch restarts, past the batches it used)."""
        self._feeds, self._steps_per_epoch, self._current = feeds, steps_per_epoch, None

    def resume_at(self, epoch: int, batch: int, rng: RNGSnapshots) -> None:
        """Continue after batch ``batch`` of epoch ``epoch`` of a saved run, with its RNG snapshots."""
        self.epoch, self.batch, self._pending, self._current = epoch, batch, rng, None

    def position(self) -> tuple[int, int]:
        """``(epoch, batches of it used)``; after an epoch's last batch: ``(next epoch, 0)``."""
        if self._steps_per_epoch and self.batch >= self._steps_per_epoch:
            return self.epoch + 1, 0
        return self.epoch, self.batch

    def next(self) -> dict[str, Any]:
        """The next step's ``task -> batch``."""
        if self._steps_per_epoch and self.batch >= self._steps_per_epoch:
            self.epoch, self.batch, self._current = self.epoch + 1, 0, None
        if self._current is None:
            self._current = self._start_epoch()
        got = self._current.next(self.batch)
        self.batch += 1
        if self._pending is not None:  # replayed the epoch's batches up to the saved step
            restore_rng(self._pending.step)
            self._pending = None
        return got

    def _start_epoch(self) -> EpochBatches:
        if self._pending is not None and self.batch == 0:  # saved at an epoch boundary
            restore_rng(self._pending.step)
            self._pending = None
        if self._pending is not None:
            self.epoch_rng = self._pending.epoch
            restore_rng(self.epoch_rng)
        else:
            self.epoch_rng = capture_rng()
        set_epoch(self._feeds, self.epoch)
        batches = EpochBatches(self._feeds)
        for index in range(self.batch):  # the batches used before the saved step
            batches.next(index)
        return batches


def move_to(batch: Any, device: torch.device) -> Any:
    """``batch`` on ``device``: tensors, objects with ``.to(device)``, and containers of them."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device)
    if isinstance(batch, Mapping):
        return type(batch)({k: move_to(v, device) for k, v in batch.items()})  # type: ignore[call-arg]
    if isinstance(batch, tuple) and hasattr(batch, "_fields"):  # namedtuple
        return type(batch)(*(move_to(v, device) for v in batch))
    if isinstance(batch, (list, tuple)):
        return type(batch)(move_to(v, device) for v in batch)
    to = getattr(batch, "to", None)
    if callable(to):
        return to(device)
    return batch
