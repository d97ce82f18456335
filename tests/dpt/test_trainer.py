"""The DPT invariants: disjoint masks, untouched coordinates equal Theta_0 bit for bit whatever the
optimiser, exact budgets at the end of growth, frozen masks afterwards, out-of-scope policies, order."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from torch import nn

from mergekit_dpt.dpt import DPTResult, DPTTrainer, StepInfo
from mergekit_dpt.errors import ParameterError
from tests.dpt.dpthelpers import TASKS2, TASKS3, TinyNet, bits_equal, loss_a, make_batches

SCOPE = r"^trunk\."


class Jitter(torch.optim.Optimizer):
    """A hostile optimiser: moves every parameter it holds, gradient or not."""

    def __init__(self, params: list[nn.Parameter]) -> None:
        super().__init__(params, {"lr": 0.01})

    @torch.no_grad()
    def step(self, closure: Callable[[], float] | None = None) -> None:  # type: ignore[override]
        for group in self.param_groups:
            for p in group["params"]:
                p.add_(0.01 * torch.sign(p.grad if p.grad is not None else p) + 1e-3)


OPTIMIZERS: dict[str, Callable[[list[nn.Parameter], str], torch.optim.Optimizer]] = {
    "adam": lambda ps, t: torch.optim.Adam(ps, lr=0.01, betas=(0.9, 0.99)),
    "adam_l2": lambda ps, t: torch.optim.Adam(ps, lr=0.01, weight_decay=0.1),
    "adamw": lambda ps, t: torch.optim.AdamW(ps, lr=0.01, weight_decay=0.5),
    "sgd_momentum_wd": lambda ps, t: torch.optim.SGD(ps, lr=0.05, momentum=0.9, nesterov=True, weight_decay=0.1),
    "jitter": lambda ps, t: Jitter(ps),
}


def _fit(tasks: dict, epochs: int = 4, **kwargs: object) -> tuple[DPTTrainer, DPTResult]:
    trainer = DPTTrainer(TinyNet(), tasks, scope=kwargs.pop("scope", SCOPE), progress=False, **kwargs)  # type: ignore[arg-type]
    return trainer, trainer.fit(make_batches(), epochs=epochs)


def _check_disjoint(result: DPTResult) -> None:
    tasks = result.tasks
    for i, a in enumerate(tasks):
        for b in tasks[i + 1 :]:
            for name in result.masks[a]:
                assert not bool((result.masks[a][name] & result.masks[b][name]).any()), (a, b, name)


def _check_untouched(result: DPTResult) -> None:
    moved = 0
    for task in result.tasks:
        for name, mask in result.masks[task].items():
            material, base = result.materials[task][name], result.base[name]
            assert bits_equal(material[~mask], base[~mask]), (task, name)
            moved += int((material[mask] != base[mask]).sum())
    assert moved > 0  # the masked coordinates did train


@pytest.mark.parametrize("opt", sorted(OPTIMIZERS))
@pytest.mark.parametrize("tasks", [TASKS2, TASKS3], ids=["2tasks", "3tasks"])
def test_masks_disjoint_and_untouched_coordinates_stay_theta0(opt: str, tasks: dict) -> None:
    trainer, result = _fit(tasks, optimizer=OPTIMIZERS[opt])
    _check_disjoint(result)
    _check_untouched(result)
    schedule = trainer.schedule
    assert schedule is not None
    for task in result.tasks:
        assert sum(int(m.sum()) for m in result.masks[task].values()) == schedule.budgets[task]
        assert all(m.dtype == torch.bool for m in result.masks[task].values())


def test_budget_met_exactly_at_end_of_growth_then_frozen() -> None:
    sizes: dict[int, dict[str, int]] = {}
    trainer = DPTTrainer(TinyNet(), TASKS3, scope=SCOPE, allocation={"a": 0.3, "b": 0.25, "c": 0.2},
                         growth_fraction=0.25, progress=False)

    def snap(info: StepInfo) -> None:
        sizes[info.step] = {t: trainer.masks.size(t) for t in trainer.cfg.tasks}

    result = trainer.fit(make_batches(), epochs=5, on_step=snap)
    schedule = trainer.schedule
    assert schedule is not None and schedule.growth_steps == 5
    scope = trainer.masks.scope_size
    assert schedule.budgets == {"a": scope * 3 // 10, "b": scope // 4, "c": scope // 5}
    assert sizes[schedule.growth_steps] == dict(schedule.budgets)
    assert sizes[schedule.growth_steps - 1] != dict(schedule.budgets)
    assert all(sizes[s] == dict(schedule.budgets) for s in range(schedule.growth_steps, schedule.total_steps + 1))
    growth_sizes = [r["size"]["a"] for r in result.log if r["phase"] == "growth"]
    assert growth_sizes == sorted(growth_sizes) and len(set(growth_sizes)) == len(growth_sizes)


def test_the_given_model_is_never_modified() -> None:
    model = TinyNet()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    ids = [id(p) for p in model.parameters()]
    trainer = DPTTrainer(model, TASKS2, scope=SCOPE, outside="shared", progress=False)
    trainer.fit(make_batches(), epochs=2)
    assert all(bits_equal(before[k], v) for k, v in model.state_dict().items())
    assert [id(p) for p in model.parameters()] == ids and all(p.requires_grad for p in model.parameters())
    assert all(m is not model for m in trainer.models.values())


def test_outside_scope_policies() -> None:
    _, own = _fit(TASKS2, outside="own")
    assert not torch.equal(own.materials["a"]["head_a.weight"], own.base["head_a.weight"])
    assert torch.equal(own.materials["b"]["head_a.weight"], own.base["head_a.weight"])  # b's loss never uses it
    _, frozen = _fit(TASKS2, outside="freeze")
    for task in frozen.tasks:
        for name in ("head_a.weight", "head_b.bias"):
            assert bits_equal(frozen.materials[task][name], frozen.base[name])
    trainer, shared = _fit(TASKS2, outside="shared")
    assert trainer.models["a"].head_a.weight is trainer.models["b"].head_a.weight
    assert trainer.models["a"].trunk[0].weight is not trainer.models["b"].trunk[0].weight
    assert torch.equal(shared.materials["a"]["head_b.weight"], shared.materials["b"]["head_b.weight"])
    assert not torch.equal(shared.materials["a"]["head_b.weight"], shared.base["head_b.weight"])


def test_whole_model_scope_with_unused_parameters_still_meets_budgets() -> None:
    trainer, result = _fit(TASKS2, scope=None, allocation={"a": 0.5, "b": 0.5}, epochs=2)
    _check_disjoint(result)
    _check_untouched(result)
    assert trainer.masks.unassigned_total() == trainer.masks.scope_size % 2


def test_forced_overlap_shares_coordinates_and_keeps_budgets() -> None:
    trainer, result = _fit(TASKS2, forced_overlap=0.3, allocation={"a": 0.4, "b": 0.4})
    shared = sum(int((result.masks["a"][n] & result.masks["b"][n]).sum()) for n in result.masks["a"])
    schedule = trainer.schedule
    assert schedule is not None and shared > 0
    assert shared <= sum(schedule.overlap_quota(schedule.quota(t, s)) for t in "ab" for s in range(8))
    for task in "ab":
        assert trainer.masks.size(task) == schedule.budgets[task]
    _check_untouched(result)


def test_allocation_order_alternate_and_rotate() -> None:
    calls: list[str] = []

    def recording(name: str) -> Callable[[nn.Module, object], torch.Tensor]:
        def loss(model: nn.Module, batch: object) -> torch.Tensor:
            calls.append(name)
            return loss_a(model, batch)  # type: ignore[arg-type]
        return loss

    tasks = {t: recording(t) for t in "abc"}
    DPTTrainer(TinyNet(), tasks, scope=SCOPE, order="rotate", progress=False).fit(make_batches(3), epochs=1)
    assert calls == list("abc" "bca" "cab")
    calls.clear()
    DPTTrainer(TinyNet(), tasks, scope=SCOPE, order=["c", "a", "b"], progress=False).fit(make_batches(2), epochs=1)
    assert calls == list("cab" "cab")


def test_per_task_learning_rates_and_loaders() -> None:
    trainer = DPTTrainer(TinyNet(), TASKS2, scope=SCOPE, lr={"a": 1e-3, "b": 5e-4}, progress=False)
    assert [trainer.copies[t].optimizer.param_groups[0]["lr"] for t in "ab"] == [1e-3, 5e-4]
    result = trainer.fit({"a": make_batches(seed=1), "b": make_batches(3, seed=2)}, epochs=2)
    assert trainer.steps_per_epoch == 3 and result.log[-1]["step"] == 6


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"allocation": {"a": 0.7, "b": 0.7}}, "add up to"),
        ({"outside": "both"}, "outside-scope policy"),
        ({"scope": r"^nothing\."}, "matches no trainable"),
        ({"growth_fraction": 0}, "growth_fraction"),
        ({"forced_overlap": 1.0}, "forced_overlap"),
        ({"lr": {"a": 1e-3}}, "lr must give"),
    ],
)
def test_invalid_options_are_refused(kwargs: dict, match: str) -> None:
    with pytest.raises(ParameterError, match=match):
        DPTTrainer(TinyNet(), TASKS2, **{"scope": SCOPE, **kwargs})  # type: ignore[arg-type]


def test_task_names_and_losses_are_checked() -> None:
    with pytest.raises(ParameterError, match="file name"):
        DPTTrainer(TinyNet(), {"a/b": loss_a}, progress=False)
    trainer = DPTTrainer(TinyNet(), {"a": lambda m, b: 1.0}, progress=False)  # type: ignore[dict-item]
    with pytest.raises(ParameterError, match="scalar tensor"):
        trainer.fit(make_batches(), epochs=1)


def test_gradients_outside_the_mask_are_zero_when_the_optimizer_steps() -> None:
    checks: list[tuple[bool, bool]] = []
    holder: dict[str, DPTTrainer] = {}

    class Recording(torch.optim.SGD):
        task = ""

        def step(self, closure: Callable[[], float] | None = None) -> None:  # type: ignore[override]
            trainer = holder["trainer"]
            for name, p in trainer.copies[self.task].scoped.items():
                mask = trainer.masks.masks[self.task][name]
                if p.grad is not None:
                    checks.append((bool((p.grad[~mask] == 0).all()), bool((p.grad[mask] != 0).any())))
            super().step(closure)

    def factory(params: list[nn.Parameter], task: str) -> torch.optim.Optimizer:
        opt = Recording(params, lr=0.01)
        opt.task = task
        return opt

    holder["trainer"] = DPTTrainer(TinyNet(), TASKS2, scope=SCOPE, optimizer=factory, max_grad_norm=0.5,
                                   progress=False)
    holder["trainer"].fit(make_batches(), epochs=2)
    assert checks and all(zero for zero, _ in checks) and any(live for _, live in checks)


def test_fit_again_continues_only_the_same_schedule() -> None:
    trainer = DPTTrainer(TinyNet(), TASKS2, scope=SCOPE, progress=False)
    first = trainer.fit(make_batches(), epochs=2)
    again = trainer.fit(make_batches(), epochs=2)  # already done: the same result
    assert again.log == first.log
    with pytest.raises(ParameterError, match="another schedule"):
        trainer.fit(make_batches(), epochs=3)


def test_progress_bar_goes_to_stderr(capsys: pytest.CaptureFixture[str]) -> None:
    DPTTrainer(TinyNet(), TASKS2, scope=SCOPE).fit(make_batches(), epochs=1)
    captured = capsys.readouterr()
    assert captured.out == "" and "DPT" in captured.err
