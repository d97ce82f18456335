"""``allocation="auto"``: task shares from the tasks' gradient statistics in a short probe.

The DPT paper lists the choice of the allocation ratio as future work; it sweeps 90:10 ... 10:90 by
hand. The probe estimates, at Theta_0, each task's diagonal empirical Fisher information
``F_t = sum_b g_b^2`` over a few batches, and measures how *spread out* it is: the coverage ``c_t`` is
the smallest fraction of the scope's coordinates that holds ``mass`` (default 90%) of ``sum F_t``. A
task whose gradient signal is spread over many coordinates needs more of them, so shares are
proportional to coverage: ``s_t = total * c_t / sum_u c_u``, clamped to ``bounds`` and renormalised.

The probe runs every copy in ``eval()`` mode (no dropout), reads the first ``batches`` batches of each
task's loader after ``set_epoch(0)``, and restores every global RNG afterwards, so it is deterministic
and does not change the batches or the random draws of the run that follows.

Sharded (FSDP: ``reduce`` given), each rank holds the Fisher values of its local shards; the coverage
is found without gathering them (:func:`sharded_coverage`: a radix descent over the float64 keys
with all-reduced per-bucket counts and Fisher sums), equal to the one-process value up to the order
of float64 sums.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import torch
from torch import nn

from mergekit_dpt.dpt.data import EpochBatches, Loaders, as_feeds, move_to, set_epoch
from mergekit_dpt.dpt.scope import ScopeSpec, scope_predicate
from mergekit_dpt.dpt.sharding import local
from mergekit_dpt.dpt.state import capture_rng, restore_rng
from mergekit_dpt.errors import ParameterError

LossFn = Callable[[nn.Module, Any], torch.Tensor]
Reduce = Callable[[torch.Tensor], None]  # sums a CPU tensor over the ranks, in place


@dataclass(frozen=True)
class AllocationProbe:
    """The shares chosen by the probe, with the statistics behind them."""

    shares: dict[str, Fraction]
    coverage: dict[str, float]  # fraction of the scope holding `mass` of the task's Fisher mass
    fisher_mass: dict[str, float]
    batches: int
    mass: float

    def to_json(self) -> dict[str, Any]:
        return {
            "shares": {t: float(s) for t, s in self.shares.items()},
            "coverage": dict(self.coverage),
            "fisher_mass": dict(self.fisher_mass),
            "batches": self.batches,
            "mass": self.mass,
        }


def coverage(fisher: Sequence[torch.Tensor], mass: float) -> float:
    """Smallest fraction of coordinates whose Fisher values sum to at least ``mass`` of the total."""
    flat = torch.cat([f.reshape(-1).double() for f in fisher])  # one-off, scope-sized
    total = float(flat.sum())
    if total <= 0:
        return 0.0
    ordered = torch.sort(flat, descending=True).values
    goal = torch.tensor([mass * total], dtype=torch.float64, device=flat.device)
    needed = int(torch.searchsorted(torch.cumsum(ordered, 0), goal))
    return min(needed + 1, flat.numel()) / flat.numel()


def sharded_coverage(fisher: Sequence[torch.Tensor], mass: float, reduce: Reduce) -> float:
    """:func:`coverage` of Fisher values sharded across ranks (each passes its local shards)."""
    flat = torch.cat([f.reshape(-1).double().cpu() for f in fisher]) if fisher else torch.zeros(0, dtype=torch.float64)
    stats = torch.tensor([float(flat.sum()), float(flat.numel())], dtype=torch.float64)
    reduce(stats)
    total, n = float(stats[0]), int(stats[1])
    if total <= 0:
        return 0.0
    target = mass * total
    keys, values = flat.view(torch.int64), flat  # non-negative doubles: the bits sort like the values
    prefix, decided, count_above, mass_above = 0, 0, 0, 0.0
    for width in (16, 16, 16, 15):  # 63 bits, most significant first
        bucket = torch.bitwise_and(torch.bitwise_right_shift(keys, 63 - decided - width), (1 << width) - 1)
        hist = torch.stack([torch.bincount(bucket, minlength=1 << width).double(),
                            torch.bincount(bucket, weights=values, minlength=1 << width)])
        reduce(hist)
        counts, sums = hist[0].flip(0), hist[1].flip(0)  # largest bucket first
        reached = torch.nonzero(mass_above + torch.cumsum(sums, 0) >= target).reshape(-1)
        if reached.numel() == 0:  # the float64 sums fall short of mass * total: every coordinate
            return 1.0
        pos = int(reached[0])
        count_above += int(counts[:pos].sum())
        mass_above += float(sums[:pos].sum())
        chosen = (1 << width) - 1 - pos
        prefix, decided = (prefix << width) | chosen, decided + width
        inside = bucket == chosen
        keys, values = keys[inside], values[inside]
    value = float(torch.tensor([prefix], dtype=torch.int64).view(torch.float64)[0])
    needed = count_above + max(1, math.ceil((target - mass_above) / value)) if value > 0 else n
    return min(needed, n) / n


def shares_from_coverage(
    cover: Mapping[str, float], total: float = 1.0, bounds: tuple[float, float] = (0.1, 0.9)
) -> dict[str, Fraction]:
    """``total * c_t / sum c``, clamped to ``bounds`` (as fractions of ``total``) and renormalised."""
    low, high = bounds
    if not 0 < low <= high < 1 or not 0 < total <= 1:
        raise ParameterError(f"auto allocation needs 0 < low <= high < 1 and 0 < total <= 1, got {bounds}, {total}")
    tasks = list(cover)
    weights = {t: max(cover[t], 1e-12) for t in tasks}
    raw = {t: w / sum(weights.values()) for t, w in weights.items()}
    for _ in range(len(tasks)):  # clamp, then spread the excess over the unclamped tasks
        clamped = {t: min(max(v, low), high) for t, v in raw.items()}
        free = [t for t in tasks if low < clamped[t] < high]
        excess = 1.0 - sum(clamped.values())
        if abs(excess) < 1e-12 or not free:
            raw = clamped
            break
        base = sum(clamped[t] for t in free)
        raw = {t: clamped[t] + (excess * clamped[t] / base if t in free else 0.0) for t in tasks}
    scale = Fraction(str(total))
    shares = {t: Fraction(round(v * 10_000), 10_000) * scale for t, v in raw.items()}
    overflow = sum(shares.values()) - scale
    if overflow > 0:  # rounding: never hand out more than `total`
        biggest = max(shares, key=lambda t: shares[t])
        shares[biggest] -= overflow
    return shares


def probe_allocation(
    model: nn.Module,
    tasks: Mapping[str, LossFn],
    loaders: Loaders,
    *,
    scope: ScopeSpec = None,
    batches: int = 8,
    mass: float = 0.9,
    total: float = 1.0,
    bounds: tuple[float, float] = (0.1, 0.9),
    device: str | torch.device | None = None,
    reduce: Reduce | None = None,
) -> AllocationProbe:
    """Task shares for :class:`~mergekit_dpt.dpt.DPTTrainer` from a gradient probe at ``model``'s weights.

    ``model`` is never modified (its gradients are restored to what they were). ``reduce``: the
    model is FSDP-sharded and its gradients arrive averaged over the ranks (see the module docstring).
    """
    if batches < 1 or not 0 < mass <= 1:
        raise ParameterError(f"the probe needs batches >= 1 and 0 < mass <= 1, got {batches}, {mass}")
    names = list(tasks)
    in_scope = scope_predicate(scope)
    params = {n: p for n, p in model.named_parameters() if p.requires_grad and p.is_floating_point() and in_scope(n)}
    if not params:
        raise ParameterError("the allocation probe found no trainable floating parameter in the scope")
    target = torch.device(device) if device is not None else next(iter(params.values())).device
    saved_rng, saved_grads, was_training = capture_rng(), {n: p.grad for n, p in params.items()}, model.training
    feeds = as_feeds(loaders, names)
    fisher = {t: {n: torch.zeros_like(local(p), dtype=torch.float32) for n, p in params.items()} for t in names}
    seen = 0
    try:
        model.eval()
        set_epoch(feeds, 0)
        epoch = EpochBatches(feeds)
        for index in range(batches):
            try:
                got = epoch.next(index)
            except ParameterError:
                break
            seen += 1
            for task in names:
                _accumulate(model, tasks[task], move_to(got[task], target), params, fisher[task])
    finally:
        restore_rng(saved_rng)
        model.train(was_training)
        for n, p in params.items():
            p.grad = saved_grads[n]
    if seen == 0:
        raise ParameterError("the allocation probe got no batch from the loaders")
    if reduce is None:
        cover = {t: coverage(list(fisher[t].values()), mass) for t in names}
        masses = {t: float(sum(float(f.sum()) for f in fisher[t].values())) for t in names}
    else:
        cover = {t: sharded_coverage(list(fisher[t].values()), mass, reduce) for t in names}
        summed = torch.tensor([sum(float(f.sum()) for f in fisher[t].values()) for t in names], dtype=torch.float64)
        reduce(summed)
        masses = dict(zip(names, (float(v) for v in summed.tolist())))
    return AllocationProbe(shares_from_coverage(cover, total, bounds), cover, masses, seen, mass)


def _accumulate(model: nn.Module, loss_fn: LossFn, batch: Any, params: Mapping[str, nn.Parameter],
                into: Mapping[str, torch.Tensor]) -> None:
    for p in params.values():
        p.grad = None
    loss = loss_fn(model, batch)
    loss.backward()
    for n, p in params.items():
        if p.grad is not None:
            into[n].add_(local(p.grad.detach()).float().square())
