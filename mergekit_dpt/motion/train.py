"""A small, reusable training loop: per batch, one or more steps, each with its own loss and optimiser.

Joint pretraining is two steps per batch (the planner's, then the forecaster's, each a fresh forward
pass); task fine-tuning is one. Every loss has the shape ``loss(model, batch) -> scalar tensor``, so the
DPT adapter can drive the same losses. Deterministic by seed: ``torch.manual_seed(seed)`` seeds the
dropout and token masking, the loader draws shuffling and rotations from (seed, epoch).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.motion.data.samples import MotionBatch, MotionLoader
from mergekit_dpt.motion.losses import GameLoss, forecaster_step_loss, plan_loss, planner_step_loss, pred_loss
from mergekit_dpt.motion.metrics import MotionMetrics, evaluate
from mergekit_dpt.optim import adam

LossFn = Callable[[nn.Module, MotionBatch], Tensor]
TASKS = ("plan", "pred")


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 10
    lr: float = 1e-3  # Adam learning rate of every step
    betas: tuple[float, float] = (0.9, 0.99)  # as in the DPT paper
    grad_clip: float = 1.0  # max gradient norm per step (0 = off)
    lr_drop_at: float = 0.8  # lr x 0.1 from this fraction of the epochs on (Social-Transmotion); 1 = never
    seed: int = 0
    keep_best: bool = True  # end with the parameters of the best validation epoch
    score_start: bool = False  # also score the starting weights; if no epoch beats them, end with them
    patience: int = 0  # stop after this many epochs without a better validation score (0 = run every epoch)

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.lr <= 0 or not 0 < self.lr_drop_at <= 1 or self.grad_clip < 0:
            raise ParameterError("epochs >= 1, lr > 0, 0 < lr_drop_at <= 1 and grad_clip >= 0 are required")
        if self.patience < 0:
            raise ParameterError(f"patience must be >= 0, got {self.patience}")

    @classmethod
    def early_stopping(cls, epochs: int, lr: float, seed: int = 0, patience: int = 2) -> TrainConfig:
        """The specialisation recipe of every post-pretraining stage: constant ``lr`` for at most ``epochs``
        epochs, validation after each, stop after ``patience`` epochs without progress, end with the best
        epoch's weights, or the starting weights if no epoch beat them."""
        return cls(epochs=epochs, lr=lr, seed=seed, lr_drop_at=1.0, keep_best=True, score_start=True,
                   patience=patience)


@dataclass
class Step:
    name: str
    loss: LossFn
    params: list[nn.Parameter]  # what this step's optimiser updates


@dataclass(frozen=True)
class EpochRecord:
    epoch: int
    losses: dict[str, float]  # mean training loss of each step
    val: MotionMetrics
    score: float  # lower is better
    seconds: float


@dataclass
class TrainResult:
    history: list[EpochRecord] = field(default_factory=list)
    best_epoch: int = 0  # -1: the starting weights were kept (no epoch beat them on validation)
    train_seconds: float = 0.0  # time in the training steps only (no validation)
    samples_seen: int = 0
    start: EpochRecord | None = None  # the starting weights' validation record (``score_start``)
    stopped_early: bool = False  # ``patience`` ran out before the last epoch

    @property
    def samples_per_s(self) -> float:
        return self.samples_seen / max(self.train_seconds, 1e-9)

    @property
    def kept_start(self) -> bool:
        return self.best_epoch < 0

    @property
    def best(self) -> EpochRecord:
        """The record of the weights the model ended with."""
        if self.kept_start and self.start is not None:
            return self.start
        return self.history[self.best_epoch]

    def describe(self) -> str:
        """One phrase: which weights were kept and why."""
        ran = f"{len(self.history)} epoch{'s' if len(self.history) != 1 else ''}"
        if self.kept_start:
            return f"{ran}, none beat the starting weights on validation: kept them"
        stop = ", stopped early" if self.stopped_early else ""
        return f"{ran}{stop}, kept epoch {self.best_epoch + 1}"


BatchHook = Callable[[int, int, int, dict[str, float]], None]  # (epoch, batch, n_batches, losses)
EpochHook = Callable[[EpochRecord], None]


def shared_params(model: nn.Module) -> list[nn.Parameter]:
    """Embeddings and both formers: the shared encoder."""
    return [p for n, p in model.named_parameters() if not n.startswith(("plan_decoder.", "pred_decoder."))]


def planner_params(model: nn.Module) -> list[nn.Parameter]:
    return shared_params(model) + list(model.get_submodule("plan_decoder").parameters())


def forecaster_params(model: nn.Module) -> list[nn.Parameter]:
    return shared_params(model) + list(model.get_submodule("pred_decoder").parameters())


def pretrain_steps(model: nn.Module, game: GameLoss = GameLoss()) -> list[Step]:
    """Joint pretraining: the planner's step (encoder + plan decoder), then the forecaster's."""
    return [
        Step("planner", functools.partial(planner_step_loss, game=game), planner_params(model)),
        Step("forecaster", functools.partial(forecaster_step_loss, game=game), forecaster_params(model)),
    ]


def finetune_steps(model: nn.Module, task: str, frozen: nn.Module | None = None, lam: float = 0.1) -> list[Step]:
    """Task fine-tuning of every parameter: ``plan`` (ADE + regret vs frozen predictions) or ``pred``."""
    if task not in TASKS:
        raise ParameterError(f"unknown task {task!r}; choose one of {TASKS}")
    loss: LossFn = functools.partial(plan_loss, frozen=frozen, lam=lam) if task == "plan" else pred_loss
    return [Step(task, loss, list(model.parameters()))]


def val_score(task: str | None) -> Callable[[MotionMetrics], float]:
    """Plan ADE, pred ADE, or (joint) their sum.

    A task with nothing to score (no valid step) adds 0; a NaN error on scored steps (a diverged
    model) scores infinity, so it is never the best epoch.
    """

    def plan(m: MotionMetrics) -> float:
        return _scored(m.plan_ade, m.n_samples - m.n_no_plan_future)

    def pred(m: MotionMetrics) -> float:
        return _scored(m.pred_ade, m.n_neighbour_steps)

    if task == "plan":
        return plan
    if task == "pred":
        return pred
    return lambda m: plan(m) + pred(m)


def _scored(value: float, count: int) -> float:
    if not count:
        return 0.0
    return value if math.isfinite(value) else math.inf


def fit(
    model: nn.Module,
    steps: Sequence[Step],
    train: MotionLoader,
    val: MotionLoader,
    cfg: TrainConfig,
    score: Callable[[MotionMetrics], float] = val_score(None),
    on_batch: BatchHook | None = None,
    on_epoch: EpochHook | None = None,
) -> TrainResult:
    """Train ``model`` in place; returns the history (and restores the best epoch if ``keep_best``)."""
    torch.manual_seed(cfg.seed)
    optims = [adam(s.params, cfg.lr, cfg.betas) for s in steps]  # fused where available
    drop_epoch = int(cfg.lr_drop_at * cfg.epochs) if cfg.lr_drop_at < 1 else cfg.epochs
    result, best, best_state = TrainResult(), float("inf"), None
    if cfg.score_start:
        start_metrics = evaluate(model, val)
        result.start = EpochRecord(-1, {}, start_metrics, score(start_metrics), 0.0)
        best, result.best_epoch = result.start.score, -1
        best_state = _snapshot(model)
    for epoch in range(cfg.epochs):
        if epoch == drop_epoch and epoch > 0:
            for opt in optims:
                for group in opt.param_groups:
                    group["lr"] = cfg.lr * 0.1
        record, count, train_time = _epoch(model, steps, optims, train, val, cfg, epoch, score, on_batch)
        result.train_seconds += train_time
        result.samples_seen += count
        result.history.append(record)
        if record.score < best:
            best, result.best_epoch = record.score, epoch
            if cfg.keep_best or cfg.score_start:
                best_state = _snapshot(model)
        if on_epoch is not None:
            on_epoch(record)
        if cfg.patience and epoch - result.best_epoch >= cfg.patience and epoch < cfg.epochs - 1:
            result.stopped_early = True
            break
    if not cfg.keep_best and not result.kept_start:
        best_state = None  # the last epoch's weights stay
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    return result


def _epoch(model: nn.Module, steps: Sequence[Step], optims: Sequence[torch.optim.Optimizer], train: MotionLoader,
           val: MotionLoader, cfg: TrainConfig, epoch: int, score: Callable[[MotionMetrics], float],
           on_batch: BatchHook | None) -> tuple[EpochRecord, int, float]:
    """One training epoch and its validation: (record, samples seen, seconds in the training steps)."""
    start, sums, count = time.perf_counter(), dict.fromkeys((s.name for s in steps), 0.0), 0
    model.train()
    train.set_epoch(epoch)
    for i, batch in enumerate(train):
        losses = {s.name: _step(model, s, opt, batch, cfg.grad_clip) for s, opt in zip(steps, optims)}
        for k, v in losses.items():
            sums[k] += v * len(batch)
        count += len(batch)
        if on_batch is not None:
            on_batch(epoch, i, len(train), losses)
    train_time = time.perf_counter() - start
    metrics = evaluate(model, val)
    record = EpochRecord(epoch, {k: v / max(count, 1) for k, v in sums.items()}, metrics, score(metrics),
                         time.perf_counter() - start)
    return record, count, train_time


def _snapshot(model: nn.Module) -> dict[str, Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _step(model: nn.Module, step: Step, opt: torch.optim.Optimizer, batch: MotionBatch, clip: float) -> float:
    model.zero_grad(set_to_none=True)
    loss = step.loss(model, batch)
    loss.backward()
    if clip > 0:
        torch.nn.utils.clip_grad_norm_(step.params, clip)
    opt.step()
    return float(loss.detach())
