"""Localize-and-Stitch with learned masks (He et al., TMLR 2025, section 3.1; reference ``localize_utils``).

For one task, a real-valued score S per coordinate parameterises the soft mask sigmoid(S) and the
model theta(S) = theta_0 + sigmoid(S) * tau. Each epoch is one full-batch step (the reference's
``train_graft``): G = sum over batches of lr * dL/dtheta * tau (a sum, as the reference's counter
stays 1), then

* ``reg="reference"`` (default, the code): S <- S - G * s'(S) + l1 * sign(S) * s'(S), sign(0) = -1;
  this pushes S away from 0 (towards binary masks), it is not the paper's L1 penalty;
* ``reg="l1"`` (the paper, a commented-out line of the code): S <- S - (G + l1) * s'(S),

with s'(S) = sigmoid(S) (1 - sigmoid(S)). S starts at +b on the top ``sparsity`` fraction of |tau| (strict
>, at least one entry) and -b elsewhere. The mask is round(sigmoid(S)) (S = 0 gives 0). Defaults are
the reference's: sigmoid_bias 5, lr 1e7, l1 1 (vision; language uses 10), 10 epochs, sparsity 1e-5.

The masks plug into the merge as ``localize_stitch`` with ``localize="mask"`` (one mask per task)::

    masks = {t: learn_mask(model, base, tau_t, loss_fn, few_shot_t) for t, tau_t in ...}
    merge("localize_stitch", base, inputs, masks=masks, localize="mask").save("merged.safetensors")

The model is evaluated with :func:`torch.func.functional_call` on the given parameters: its own
weights are never modified (its train/eval flag is restored afterwards).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from mergekit_dpt.errors import KeyMismatchError, ParameterError, format_names
from mergekit_dpt.select import TieRule, select_topk

Forward = Callable[..., Any]
LossFn = Callable[[Forward, Any], torch.Tensor]


@dataclass(frozen=True)
class LearnedMaskConfig:
    sparsity: float = 1e-5  # fraction of |tau| initialised inside the mask (the reference's init)
    sigmoid_bias: float = 5.0  # |S| at initialisation
    lr: float = 1e7  # multiplies the raw gradient
    l1: float = 1.0  # regulariser strength (vision 1, language 10)
    epochs: int = 10
    reg: str = "reference"  # "reference" (the code) | "l1" (the paper)

    def __post_init__(self) -> None:
        if self.reg not in ("reference", "l1"):
            raise ParameterError(f"reg must be 'reference' or 'l1', got {self.reg!r}")
        if not 0 < self.sparsity <= 1 or self.epochs < 0 or self.sigmoid_bias <= 0:
            raise ParameterError("need 0 < sparsity <= 1, epochs >= 0 and sigmoid_bias > 0")


def initial_scores(tau: Mapping[str, torch.Tensor], sparsity: float, bias: float) -> dict[str, torch.Tensor]:
    """S = +bias on the top-``sparsity`` entries of |tau| over all tensors (strict >, k >= 1), else -bias."""
    total = sum(t.numel() for t in tau.values())
    count = max(1, int(total * sparsity))
    selection = select_topk(dict(tau), count=count, rule=TieRule.STRICT_GT)
    return {name: torch.where(selection.mask(name, t), bias, -bias).to(torch.float32) for name, t in tau.items()}


def score_step(scores: torch.Tensor, grad: torch.Tensor, l1: float, reg: str) -> torch.Tensor:
    """One update of the scores given G = lr * dL/dtheta * tau (see the module docstring)."""
    sig = torch.sigmoid(scores)
    slope = sig * (1 - sig)
    if reg == "l1":
        return scores - (grad + l1) * slope
    return scores - grad * slope + l1 * torch.where(scores > 0, slope, -slope)


def learn_mask(
    model: torch.nn.Module,
    base: Mapping[str, torch.Tensor],
    task_vector: Mapping[str, torch.Tensor],
    loss_fn: LossFn,
    data: Iterable[Any],
    *,
    names: Sequence[str] | None = None,
    config: LearnedMaskConfig = LearnedMaskConfig(),
) -> dict[str, torch.Tensor]:
    """The learned bool mask of one task: ``{name: mask}`` over ``names`` (default: every tensor of
    ``task_vector`` that is a parameter of ``model``).

    ``loss_fn(forward, batch)`` returns the task loss of one batch, calling ``forward(*inputs)`` to run
    the model on theta(S); ``data`` is iterated once per epoch (a list, or a re-iterable loader).
    """
    params = dict(model.named_parameters())
    chosen = list(names) if names is not None else [n for n in task_vector if n in params]
    missing = [n for n in chosen if n not in params or n not in base or n not in task_vector]
    if missing or not chosen:
        raise KeyMismatchError(f"learn_mask: no parameter, base value and task vector for {format_names(missing)}"
                               if missing else "learn_mask: no tensor of the task vector is a model parameter",
                               missing=missing)
    tau = {n: task_vector[n].detach().float() for n in chosen}
    theta0 = {n: base[n].detach().float() for n in chosen}
    scores = initial_scores(tau, config.sparsity, config.sigmoid_bias)
    was_training = model.training
    model.eval()
    try:
        for _ in range(config.epochs):
            grads = _accumulated_grads(model, theta0, tau, scores, loss_fn, data, config.lr)
            scores = {n: score_step(scores[n], grads[n], config.l1, config.reg) for n in chosen}
    finally:
        model.train(was_training)
    return {n: torch.round(torch.sigmoid(scores[n])).bool() for n in chosen}


def _accumulated_grads(
    model: torch.nn.Module, theta0: Mapping[str, torch.Tensor], tau: Mapping[str, torch.Tensor],
    scores: Mapping[str, torch.Tensor], loss_fn: LossFn, data: Iterable[Any], lr: float,
) -> dict[str, torch.Tensor]:
    """G = sum over batches of lr * dL/dtheta(S) * tau (the soft mask, no rounding)."""
    from torch.func import functional_call

    total = {n: torch.zeros_like(t) for n, t in tau.items()}
    for batch in data:
        weights = {n: (theta0[n] + torch.sigmoid(scores[n]) * tau[n]).requires_grad_(True) for n in tau}

        def forward(*args: Any, _w: dict[str, torch.Tensor] = weights, **kwargs: Any) -> Any:
            return functional_call(model, _w, args, kwargs, strict=False)

        loss = loss_fn(forward, batch)
        grads = torch.autograd.grad(loss, [weights[n] for n in tau], allow_unused=True)
        for n, g in zip(tau, grads):
            if g is not None:
                total[n] += lr * g.detach() * tau[n]
    return total
