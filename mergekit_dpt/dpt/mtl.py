"""Multi-task-learning baselines for the study: PCGrad and CAGrad for joint training of one model.

Specification: ``shared/reference/merge-methods.md`` §9 (test vectors §11.6). Each task's gradient
over the *shared* parameters is a mapping ``name -> tensor``; inner products are summed tensor by
tensor (nothing is concatenated). Parameters that only one task reaches get that task's gradient.

* **PCGrad** (Yu et al. 2020): for each task i, ``g_i' = g_i``, then for every other task j (in the
  given order, or shuffled by ``seed``) with ``g_i' . g_j < 0``: ``g_i' -= (g_i' . g_j / |g_j|^2) g_j``,
  always projecting onto the *original* g_j. Reduction: ``sum`` (paper Algorithm 1 and the official
  code; the default) or ``mean`` (what the PyTorch port does for shared parameters).
* **CAGrad** (Liu et al. 2021): ``g_0 = mean_i g_i``; weights w on the simplex minimise
  ``g_w . g_0 + c |g_0| |g_w|``; ``d = g_0 + (c |g_0| / |g_w|) g_w``, divided by ``1 + c^2``
  (``rescale=1``, the reference runs), ``1 + c`` (``rescale=2``) or kept (``rescale=0``). Two tasks use
  the reference's bounded scalar search over ``x in [0, 1]``, more tasks SLSQP over the simplex (as
  the NYUv2 reference). The result is on the scale of the **mean** gradient; ``scale_by_tasks=True``
  multiplies it by the number of tasks (the Cityscapes trainer's "match the sum loss").
* ``SumGrad`` / ``MeanGrad``: plain joint training with the sum or the mean of the task gradients.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import torch
from torch import nn

from mergekit_dpt.dpt import distributed as ddp
from mergekit_dpt.dpt.data import EpochBatches, Loaders, as_feeds, count_steps, move_to, set_epoch
from mergekit_dpt.dpt.optim import OptimizerFactory, build_optimizer
from mergekit_dpt.dpt.scope import ScopeSpec, scope_predicate
from mergekit_dpt.errors import ParameterError

Grads = Mapping[str, torch.Tensor]


def dot(a: Grads, b: Grads) -> float:
    """Inner product of two gradients over their common tensors (float64 accumulation)."""
    return float(sum(torch.dot(a[k].reshape(-1).double(), b[k].reshape(-1).double()) for k in a))


def _combine(grads: Sequence[Grads], weights: Sequence[float]) -> dict[str, torch.Tensor]:
    keys = list(grads[0])
    return {k: sum((w * g[k] for w, g in zip(weights, grads)), torch.zeros_like(grads[0][k])) for k in keys}


class Combiner(Protocol):
    """Turns per-task gradients of the shared parameters into one update direction."""

    def __call__(self, grads: Sequence[Grads]) -> dict[str, torch.Tensor]: ...


def pcgrad(grads: Sequence[Grads], reduction: str = "sum", seed: int | None = None) -> dict[str, torch.Tensor]:
    """PCGrad over the tasks' gradients (see the module docstring)."""
    if reduction not in ("sum", "mean"):
        raise ParameterError(f"PCGrad reduction must be 'sum' or 'mean', got {reduction!r}")
    n = len(grads)
    if n == 0:
        raise ParameterError("PCGrad needs at least one task gradient")
    norms2 = [dot(g, g) for g in grads]
    projected = []
    for i in range(n):
        others = [j for j in range(n) if j != i]
        if seed is not None:
            gen = torch.Generator().manual_seed(seed * 1_000_003 + i)
            others = [others[k] for k in torch.randperm(len(others), generator=gen).tolist()]
        gi = {k: v.clone() for k, v in grads[i].items()}
        for j in others:
            d = dot(gi, grads[j])
            if d < 0 and norms2[j] > 0:
                for k in gi:
                    gi[k] -= (d / norms2[j]) * grads[j][k]
        projected.append(gi)
    weight = 1.0 if reduction == "sum" else 1.0 / n
    return _combine(projected, [weight] * n)


def cagrad(grads: Sequence[Grads], c: float = 0.4, rescale: int = 1) -> dict[str, torch.Tensor]:
    """CAGrad over the tasks' gradients, on the mean-gradient scale (see the module docstring)."""
    if rescale not in (0, 1, 2):
        raise ParameterError(f"CAGrad rescale must be 0, 1 or 2, got {rescale}")
    if c < 0:
        raise ParameterError(f"CAGrad c must be >= 0, got {c}")
    n = len(grads)
    gram = [[dot(grads[i], grads[j]) for j in range(n)] for i in range(n)]
    if n == 1 or c == 0:
        return _combine(grads, [1.0 / n] * n)
    weights, coef = _cagrad_two(gram, c) if n == 2 else _cagrad_many(gram, c)
    gw_norm = math.sqrt(max(sum(weights[i] * weights[j] * gram[i][j] for i in range(n) for j in range(n)), 0.0) + 1e-8)
    lam = coef / (gw_norm + 1e-8)
    scale = {0: 1.0, 1: 1.0 / (1.0 + c * c), 2: 1.0 / (1.0 + c)}[rescale]
    return _combine(grads, [(1.0 / n + lam * w) * scale for w in weights])


def _cagrad_two(gram: list[list[float]], c: float) -> tuple[list[float], float]:
    """The Cityscapes reference: bounded scalar search for x, g_w = x g1 + (1 - x) g2."""
    from scipy.optimize import minimize_scalar

    g11, g12, g22 = gram[0][0], gram[0][1], gram[1][1]
    coef = c * 0.5 * math.sqrt(max(g11 + g22 + 2 * g12, 0.0))

    def objective(x: float) -> float:
        return (coef * math.sqrt(max(x * x * (g11 + g22 - 2 * g12) + 2 * x * (g12 - g22) + g22, 0.0) + 1e-8)
                + 0.5 * x * (g11 + g22 - 2 * g12) + (0.5 + x) * (g12 - g22) + g22)

    x = float(minimize_scalar(objective, bounds=(0.0, 1.0), method="bounded").x)
    return [x, 1.0 - x], coef


def _cagrad_many(gram: list[list[float]], c: float) -> tuple[list[float], float]:
    """The NYUv2 reference: SLSQP over the simplex."""
    import numpy as np
    from scipy.optimize import minimize

    a = np.asarray(gram, dtype=np.float64)
    n = a.shape[0]
    start = np.ones(n) / n
    coef = float(c * math.sqrt(a.mean() + 1e-8) + 1e-8)

    def objective(x: Any) -> float:
        return float(x @ a @ start + coef * math.sqrt(max(float(x @ a @ x), 0.0) + 1e-8))

    res = minimize(objective, start, bounds=[(0.0, 1.0)] * n,
                   constraints=({"type": "eq", "fun": lambda x: 1.0 - float(np.sum(x))},))
    return [float(v) for v in res.x], coef


@dataclass(frozen=True)
class SumGrad:
    def __call__(self, grads: Sequence[Grads]) -> dict[str, torch.Tensor]:
        return _combine(grads, [1.0] * len(grads))


@dataclass(frozen=True)
class MeanGrad:
    def __call__(self, grads: Sequence[Grads]) -> dict[str, torch.Tensor]:
        return _combine(grads, [1.0 / len(grads)] * len(grads))


@dataclass(frozen=True)
class PCGrad:
    reduction: str = "sum"  # "sum" (paper) or "mean" (PyTorch port)
    seed: int | None = None  # shuffle the projection order per task (None: the given order)

    def __call__(self, grads: Sequence[Grads]) -> dict[str, torch.Tensor]:
        return pcgrad(grads, self.reduction, self.seed)


@dataclass(frozen=True)
class CAGrad:
    c: float = 0.4  # the reference run scripts' alpha
    rescale: int = 1  # 0: d, 1: d / (1 + c^2), 2: d / (1 + c)
    scale_by_tasks: bool = False  # multiply by the number of tasks (sum-loss scale)

    def __call__(self, grads: Sequence[Grads]) -> dict[str, torch.Tensor]:
        out = cagrad(grads, self.c, self.rescale)
        if self.scale_by_tasks:
            out = {k: v * len(grads) for k, v in out.items()}
        return out


@dataclass
class MTLResult:
    model: nn.Module
    losses: list[dict[str, float]] = field(default_factory=list)  # per step, per task


def mtl_train(
    model: nn.Module,
    tasks: Mapping[str, Callable[[nn.Module, Any], torch.Tensor]],
    loaders: Loaders,
    *,
    combiner: Combiner | None = None,
    epochs: int = 1,
    steps_per_epoch: int | None = None,
    shared: ScopeSpec = None,
    optimizer: OptimizerFactory | None = None,
    lr: float = 1e-4,
    device: str | torch.device | None = None,
    seed: int | None = 0,
) -> MTLResult:
    """Joint training of a copy of ``model`` with per-task losses combined by ``combiner``.

    ``shared`` selects the shared parameters by name (regex or predicate); by default a parameter is
    shared when at least two tasks give it a gradient in that step. Default combiner: :class:`SumGrad`.
    ``optimizer(params, "mtl")`` builds the optimiser (default: Adam with ``lr``).
    """
    combine = combiner or SumGrad()
    target = torch.device(device) if device is not None else next(model.parameters()).device
    work = copy.deepcopy(model).to(target)
    named = [(n, p) for n, p in work.named_parameters() if p.requires_grad]
    opt = build_optimizer(optimizer, [p for _, p in named], "mtl", lr)
    is_shared = scope_predicate(shared) if shared is not None else None
    if seed is not None:
        torch.manual_seed(seed)
    feeds = as_feeds(loaders, list(tasks))
    spe = count_steps(feeds, steps_per_epoch)
    result = MTLResult(work)
    work.train()
    for epoch in range(epochs):
        set_epoch(feeds, epoch)
        batches = EpochBatches(feeds)
        for index in range(spe):
            got = batches.next(index)
            per_task, losses = {}, {}
            for task, loss_fn in tasks.items():
                loss = loss_fn(work, move_to(got[task], target))
                grads = torch.autograd.grad(loss, [p for _, p in named], allow_unused=True)
                per_task[task] = _averaged(named, grads)
                losses[task] = float(loss.detach())
            _apply(named, per_task, combine, is_shared)
            opt.step()
            result.losses.append(losses)
    work.eval()
    return result


def _averaged(
    named: Sequence[tuple[str, nn.Parameter]], grads: Sequence[torch.Tensor | None]
) -> dict[str, torch.Tensor]:
    """One task's gradients by name, averaged over ranks under torchrun (unused parameters left out)."""
    averaged = ddp.average_tensors(grads, [p for _, p in named])
    return {name: g for (name, _), g in zip(named, averaged) if g is not None}


def _apply(
    named: Sequence[tuple[str, nn.Parameter]],
    per_task: Mapping[str, Mapping[str, torch.Tensor]],
    combine: Combiner,
    is_shared: Callable[[str], bool] | None,
) -> None:
    """Write the combined gradient of every parameter into ``.grad``."""
    for _, p in named:
        p.grad = None
    users = {name: [t for t in per_task if name in per_task[t]] for name, _ in named}
    shared = [n for n, _ in named if (is_shared(n) if is_shared else len(users[n]) >= 2) and users[n]]
    params = dict(named)
    if shared:
        task_grads = [{n: per_task[t].get(n, torch.zeros_like(params[n])) for n in shared} for t in per_task]
        for name, g in combine(task_grads).items():
            params[name].grad = g
    for name in set(params) - set(shared):
        if users[name]:
            params[name].grad = sum((per_task[t][name] for t in users[name][1:]), per_task[users[name][0]][name])
