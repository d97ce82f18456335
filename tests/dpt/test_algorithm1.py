"""The trainer against Algorithm 1 of the DPT paper written the plain way, and the promise that a
coordinate joins a mask with fresh optimiser state."""

from __future__ import annotations

import copy
import re
from collections.abc import Callable, Mapping
from typing import Any

import pytest
import torch
from torch import nn

from mergekit_dpt.dpt import DPTTrainer, StepInfo
from tests.dpt.dpthelpers import TASKS2, TASKS3, TinyNet, bits_equal, make_batches

SCOPE = r"^trunk\."
LossFn = Callable[[nn.Module, Any], torch.Tensor]


def adam_wd(params: list[nn.Parameter], task: str = "") -> torch.optim.Optimizer:
    """Adam with L2 weight decay inside it: coordinates outside a mask accumulate moments from it."""
    return torch.optim.Adam(params, lr=1e-2, betas=(0.9, 0.99), weight_decay=0.5)


def reference_dpt(model: nn.Module, losses: Mapping[str, LossFn], batches: list[Any], steps: int,
                  ) -> tuple[dict[str, nn.Module], dict[str, torch.Tensor]]:
    """Algorithm 1 with argsort, flat bool masks over the scope and torch.where (equal shares, growth 1:1)."""
    theta0 = {n: p.detach().clone() for n, p in model.named_parameters()}
    names = sorted(n for n in theta0 if re.search(SCOPE, n))  # position order breaks ties
    sizes = [theta0[n].numel() for n in names]
    growth, budget = steps // 2, sum(sizes) // len(losses)
    copies = {t: copy.deepcopy(model) for t in losses}
    opts = {t: adam_wd(list(f.parameters())) for t, f in copies.items()}
    masks = {t: torch.zeros(sum(sizes), dtype=torch.bool) for t in losses}
    for step in range(steps):
        for task, loss_fn in losses.items():  # for each task t in turn
            f, opt = copies[task], opts[task]
            params = dict(f.named_parameters())
            opt.zero_grad(set_to_none=True)
            loss_fn(f, batches[step % len(batches)]).backward()  # L_t and its gradient on f_t
            grad = torch.cat([params[n].grad.reshape(-1) for n in names])  # type: ignore[union-attr]
            k = budget * (step + 1) // growth - budget * step // growth if step < growth else 0
            free = ~torch.stack(list(masks.values())).any(0)  # M_1 = ... = M_N = 0
            new = torch.argsort(torch.where(free, grad.abs(), -1.0), descending=True, stable=True)[:k]
            masks[task][new] = True  # M_t = 1 at the top-K unassigned coordinates by |grad|
            fresh = torch.zeros_like(masks[task])
            fresh[new] = True
            for name, inside, joined in zip(names, masks[task].split(sizes), fresh.split(sizes)):
                p, inside, joined = params[name], inside.view_as(params[name]), joined.view_as(params[name])
                for moment in ("exp_avg", "exp_avg_sq"):  # a coordinate joins M_t with fresh Adam moments
                    if moment in opt.state[p]:
                        opt.state[p][moment].masked_fill_(joined, 0.0)
                p.grad = torch.where(inside, p.grad, 0.0)  # type: ignore[arg-type]
            opt.step()  # f_t <- f_t - eta * Adam(grad * M_t)
            with torch.no_grad():  # coordinates outside M_t stay Theta_0
                for name, inside in zip(names, masks[task].split(sizes)):
                    params[name].copy_(torch.where(inside.view_as(params[name]), params[name], theta0[name]))
    return copies, masks


@pytest.mark.parametrize("tasks", [TASKS2, TASKS3], ids=["2tasks", "3tasks"])
def test_trainer_equals_plain_algorithm1_bit_for_bit(tasks: dict[str, LossFn]) -> None:
    batches, epochs = make_batches(), 4  # 16 steps: 8 growth, 8 frozen
    trainer = DPTTrainer(TinyNet(), tasks, scope=SCOPE, optimizer=adam_wd, progress=False)
    result = trainer.fit(batches, epochs=epochs)
    copies, masks = reference_dpt(TinyNet(), tasks, batches, epochs * len(batches))
    assert trainer.schedule is not None and trainer.schedule.growth_steps == 8
    for task in tasks:
        flat = torch.cat([result.masks[task][n].reshape(-1) for n in sorted(result.masks[task])])
        assert torch.equal(flat, masks[task]), task
        for name, value in copies[task].state_dict().items():
            assert bits_equal(result.materials[task][name], value), (task, name)


def test_a_coordinate_joins_a_mask_with_fresh_optimizer_state() -> None:
    """Right after the step in which a coordinate joins M_t, its Adam moments hold that step's
    gradient only: (1 - beta) * g and (1 - beta2) * g^2 with g = grad + wd * Theta_0, not what weight
    decay accumulated while it was outside the mask."""
    trainer = DPTTrainer(TinyNet(), TASKS2, scope=SCOPE, optimizer=adam_wd, progress=False)
    theta0 = {n: trainer.base[n] for n in trainer.plan.scoped}
    before = {t: trainer.masks.cpu(t) for t in TASKS2}
    checked = [0]

    def on_step(info: StepInfo) -> None:
        for task in TASKS2:
            c, now = trainer.copies[task], trainer.masks.cpu(task)
            for name, p in c.scoped.items():
                joined = now[name] & ~before[task][name]
                if info.step < 2 or not bool(joined.any()):
                    continue
                state = c.optimizer.state[p]
                g = (p.grad + 0.5 * theta0[name])[joined]  # type: ignore[operator]
                assert torch.allclose(state["exp_avg"][joined], 0.1 * g, rtol=1e-5, atol=1e-12), (task, name)
                assert torch.allclose(state["exp_avg_sq"][joined], 0.01 * g * g, rtol=1e-5, atol=1e-12), (task, name)
                checked[0] += int(joined.sum())
            before[task] = now

    trainer.fit(make_batches(), epochs=4, on_step=on_step)
    assert checked[0] > 100  # coordinates that joined after several steps outside their mask
