"""How many coordinates each task may own, when it gets them, and in which order tasks pick.

All arithmetic is exact (fractions of integers), so a schedule is the same on every machine:

* **Budget.** A task with allocation share ``a_t`` (a fraction of the DPT scope, default ``1/N``) owns
  ``B_t = floor(S * a_t)`` coordinates at the end of growth, where ``S`` is the number of coordinates
  in the scope. Shares must add up to at most 1.
* **Growth steps.** With ``T`` training steps and growth fraction ``g`` (the paper's growth:frozen
  ratios 1:3, 1:1, 3:1 are ``g = 0.25, 0.5, 0.75``), masks grow during the first
  ``G = max(1, floor(T * g))`` steps and are frozen afterwards.
* **Per-step quota.** At growth step ``s`` (0-based) task t receives
  ``K_t(s) = floor(B_t (s+1) / G) - floor(B_t s / G)`` new coordinates: the budget spread as evenly as
  integers allow (quotas differ by at most one), and ``sum_s K_t(s) = B_t`` exactly.
* **Forced overlap** (the paper's causal study): a share ``f`` of each quota, ``floor(K_t(s) f)``, is
  drawn from coordinates other tasks already own (and t does not); when fewer are available the rest
  comes from the unassigned pool, so budgets are still met exactly.
* **Order.** ``alternate``: every step, every task in the configured order (Algorithm 1; for N tasks
  this is a round robin). ``rotate``: the same, but the task that picks first advances by one each
  step, so no task always gets the first choice of the unassigned coordinates.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction

from mergekit_dpt.errors import ParameterError


class Order(str, enum.Enum):
    """Which task picks first in a step."""

    ALTERNATE = "alternate"  # the configured order every step (Algorithm 1; round robin for N tasks)
    ROTATE = "rotate"  # the first picker advances by one task each step

    @classmethod
    def parse(cls, value: str | Order) -> Order:
        if isinstance(value, Order):
            return value
        try:
            return cls(value)
        except ValueError:
            known = ", ".join(o.value for o in cls)
            raise ParameterError(
                f"unknown order {value!r}; choose one of {known} or give a list of task names"
            ) from None


def exact(value: float, what: str) -> Fraction:
    """A finite number as an exact fraction (floats through their shortest decimal repr)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, Fraction)):
        raise ParameterError(f"{what} must be a number, got {value!r}")
    if isinstance(value, float) and not math.isfinite(value):
        raise ParameterError(f"{what} must be finite, got {value}")
    return Fraction(value) if isinstance(value, (int, Fraction)) else Fraction(str(value))


def resolve_shares(tasks: Sequence[str], allocation: Mapping[str, float] | None) -> dict[str, Fraction]:
    """Each task's share of the scope: ``allocation`` checked, or ``1/N`` each."""
    if allocation is None:
        return {t: Fraction(1, len(tasks)) for t in tasks}
    unknown = sorted(set(allocation) - set(tasks))
    missing = [t for t in tasks if t not in allocation]
    if unknown or missing:
        raise ParameterError(
            f"allocation must give a share for every task and only for tasks: missing {missing}, "
            f"unknown {unknown}; tasks are {list(tasks)}"
        )
    shares = {t: exact(allocation[t], f"allocation[{t!r}]") for t in tasks}
    for t, share in shares.items():
        if not 0 < share <= 1:
            raise ParameterError(f"allocation[{t!r}] = {allocation[t]} must lie in (0, 1] (a share of the scope)")
    if sum(shares.values()) > 1:
        raise ParameterError(
            f"allocation shares add up to {float(sum(shares.values())):g} > 1; each is the share of the DPT "
            "scope one task may own, and masks are disjoint, so they must add up to at most 1"
        )
    return shares


def resolve_order(tasks: Sequence[str], order: str | Order | Sequence[str]) -> tuple[Order, tuple[str, ...]]:
    """``(rule, base order)``: a list of task names fixes the base order (used with ``alternate``)."""
    if isinstance(order, (str, Order)):
        return Order.parse(order), tuple(tasks)
    names = tuple(order)
    if sorted(names) != sorted(tasks):
        raise ParameterError(f"order {list(names)} must list every task exactly once: {list(tasks)}")
    return Order.ALTERNATE, names


@dataclass(frozen=True)
class Schedule:
    """The allocation plan of one run (see the module docstring for the formulas)."""

    tasks: tuple[str, ...]  # the base order
    order: Order
    scope_size: int
    total_steps: int
    growth_steps: int
    budgets: Mapping[str, int]
    forced_overlap: Fraction

    @classmethod
    def build(
        cls,
        tasks: Sequence[str],
        order: Order,
        scope_size: int,
        shares: Mapping[str, Fraction],
        total_steps: int,
        growth_fraction: Fraction,
        forced_overlap: Fraction,
    ) -> Schedule:
        if total_steps < 1:
            raise ParameterError(f"a DPT run needs at least one training step, got {total_steps}")
        growth = max(1, math.floor(total_steps * growth_fraction))
        budgets = {t: math.floor(scope_size * shares[t]) for t in tasks}
        return cls(tuple(tasks), order, scope_size, total_steps, growth, budgets, forced_overlap)

    def phase(self, step: int) -> str:
        """``growth`` or ``frozen`` for the 0-based step index."""
        return "growth" if step < self.growth_steps else "frozen"

    def quota(self, task: str, step: int) -> int:
        """New coordinates task ``task`` receives at 0-based step ``step`` (0 once growth is over)."""
        if step >= self.growth_steps:
            return 0
        budget, growth = self.budgets[task], self.growth_steps
        return (budget * (step + 1)) // growth - (budget * step) // growth

    def overlap_quota(self, count: int) -> int:
        """How many of ``count`` new coordinates must come from other tasks' masks."""
        return math.floor(count * self.forced_overlap)

    def task_order(self, step: int) -> tuple[str, ...]:
        """The order in which tasks train (and pick coordinates) at 0-based step ``step``."""
        if self.order is Order.ROTATE and self.tasks:
            shift = step % len(self.tasks)
            return self.tasks[shift:] + self.tasks[:shift]
        return self.tasks

    def to_json(self) -> dict[str, object]:
        return {
            "tasks": list(self.tasks),
            "order": self.order.value,
            "scope_size": self.scope_size,
            "total_steps": self.total_steps,
            "growth_steps": self.growth_steps,
            "budgets": dict(self.budgets),
            "forced_overlap": str(self.forced_overlap),
        }
