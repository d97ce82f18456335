"""The validated options of a DPT run (also written into every output's metadata)."""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

from mergekit_dpt.dpt.allocation import Order, exact, resolve_order, resolve_shares
from mergekit_dpt.dpt.scope import Outside
from mergekit_dpt.errors import ParameterError

_TASK_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


@dataclass(frozen=True)
class DPTConfig:
    """Every scalar option of :class:`~mergekit_dpt.dpt.DPTTrainer`, checked once."""

    tasks: tuple[str, ...]  # the configured order
    shares: Mapping[str, Fraction]  # share of the scope each task may own
    growth_fraction: Fraction  # share of the steps with growing masks (paper: 1/2)
    order: Order
    forced_overlap: Fraction  # share of each new allocation drawn from other tasks' masks (paper: 0..0.3)
    outside: Outside
    lr: Mapping[str, float]  # per task (used by the default optimiser)
    max_grad_norm: float | None  # clip each task's masked gradient to this norm (None = off)
    seed: int | None  # seeds torch's global RNG at the start of a fresh run
    train_mode: bool  # copies in train() mode while fitting (dropout on)
    log_every: int
    auto_allocation: bool = False  # shares come from a gradient probe at the start of fit()

    @classmethod
    def build(
        cls,
        tasks: Sequence[str],
        *,
        allocation: Mapping[str, float] | str | None,
        growth_fraction: float,
        order: str | Order | Sequence[str],
        forced_overlap: float,
        outside: str | Outside,
        lr: float | Mapping[str, float],
        max_grad_norm: float | None,
        seed: int | None,
        train_mode: bool,
        log_every: int,
    ) -> DPTConfig:
        names = _check_tasks(tasks)
        auto = isinstance(allocation, str)
        if auto and allocation != "auto":
            raise ParameterError(f"allocation must be a mapping task -> share, None or 'auto', got {allocation!r}")
        rule, base_order = resolve_order(names, order)
        growth = exact(growth_fraction, "growth_fraction")
        if not 0 < growth <= 1:
            raise ParameterError(f"growth_fraction = {growth_fraction} must lie in (0, 1] (paper: 0.5)")
        overlap = exact(forced_overlap, "forced_overlap")
        if not 0 <= overlap < 1:
            raise ParameterError(f"forced_overlap = {forced_overlap} must lie in [0, 1) (a fraction, e.g. 0.1 = 10%)")
        if max_grad_norm is not None and not (math.isfinite(max_grad_norm) and max_grad_norm > 0):
            raise ParameterError(f"max_grad_norm must be a positive number or None, got {max_grad_norm}")
        if log_every < 1:
            raise ParameterError(f"log_every must be >= 1, got {log_every}")
        return cls(
            tasks=base_order,
            shares=resolve_shares(names, None if isinstance(allocation, str) else allocation),
            growth_fraction=growth,
            order=rule,
            forced_overlap=overlap,
            outside=Outside.parse(outside),
            lr=_per_task_lr(names, lr),
            max_grad_norm=max_grad_norm,
            seed=seed,
            train_mode=train_mode,
            log_every=log_every,
            auto_allocation=auto,
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "tasks": list(self.tasks),
            "allocation": {t: str(s) for t, s in self.shares.items()},
            "auto_allocation": self.auto_allocation,
            "growth_fraction": str(self.growth_fraction),
            "order": self.order.value,
            "forced_overlap": str(self.forced_overlap),
            "outside": self.outside.value,
            "lr": dict(self.lr),
            "max_grad_norm": self.max_grad_norm,
            "seed": self.seed,
            "train_mode": self.train_mode,
            "log_every": self.log_every,
        }


def _check_tasks(tasks: Sequence[str]) -> tuple[str, ...]:
    names = tuple(tasks)
    if not names:
        raise ParameterError("DPT needs at least one task")
    if len(set(names)) != len(names):
        raise ParameterError(f"task names must be unique, got {list(names)}")
    for name in names:
        if not isinstance(name, str) or not _TASK_NAME.match(name):
            raise ParameterError(
                f"task name {name!r} is not usable as a file name; use letters, digits, '_', '-', '.'"
            )
    return names


def _per_task_lr(tasks: Sequence[str], lr: float | Mapping[str, float]) -> dict[str, float]:
    if isinstance(lr, Mapping):
        missing = [t for t in tasks if t not in lr]
        unknown = sorted(set(lr) - set(tasks))
        if missing or unknown:
            raise ParameterError(f"lr must give a rate for every task: missing {missing}, unknown {unknown}")
        rates = {t: float(lr[t]) for t in tasks}
    else:
        rates = dict.fromkeys(tasks, float(lr))
    for t, rate in rates.items():
        if not (math.isfinite(rate) and rate > 0):
            raise ParameterError(f"lr of task {t!r} must be a positive number, got {rate}")
    return rates
