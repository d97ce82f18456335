"""Feeding batches to tasks: per-task loaders or one loader for every task, epochs, devices.

``loaders`` is either a mapping ``task -> iterable of batches`` or one iterable whose every batch
serves every task. An epoch is ``steps_per_epoch`` steps (default: the length of the shortest loader);
each epoch re-iterates every loader after calling ``set_epoch(epoch)`` on it and on its ``sampler``
when they have one (``DistributedSampler``, the motion loaders), so shuffling can be seeded per epoch.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from typing import Any

import torch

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
