"""DPT on the motion model: plan and pred materials with disjoint encoder parameters.

The planning task is the planner's fine-tuning loss (ADE + collision regret against the frozen base's
predictions), the prediction task pure ADE (:mod:`mergekit_dpt.motion.losses`). The DPT scope is the
shared encoder (``embed``, ``local_former``, ``global_former``); each task's own decoder lies outside
it and is trained by that task alone (policy ``own``), as in the paper's unified model.
"""

from __future__ import annotations

import functools
import os
import time
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

from torch import Tensor, nn

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.groups import GROUPS_METADATA_KEY
from mergekit_dpt.motion.checkpoint import CONFIG_KEY, DATA_KEY, load_model, read_metadata
from mergekit_dpt.motion.data.spec import DataSpec, build_loaders
from mergekit_dpt.motion.losses import plan_loss, pred_loss
from mergekit_dpt.motion.metrics import MotionMetrics, evaluate
from mergekit_dpt.motion.train import LossFn, val_score

ENCODER_SCOPE = r"^(embed|local_former|global_former)\."
PathLike = str | os.PathLike[str]


def parse_ratio(text: str, names: tuple[str, str] = ("plan", "pred")) -> dict[str, float] | str:
    """``"50:50"`` -> ``{"plan": 0.5, "pred": 0.5}`` (parts are normalised); ``"auto"`` passes through."""
    if text == "auto":
        return "auto"
    parts = text.split(":")
    try:
        values = [Fraction(p.strip()) for p in parts]
    except (ValueError, ZeroDivisionError):
        raise ParameterError(f"--allocation expects PLAN:PRED such as 50:50 or 'auto', got {text!r}") from None
    if len(values) != len(names) or any(v <= 0 for v in values):
        raise ParameterError(f"--allocation expects {len(names)} positive parts such as 50:50, got {text!r}")
    return {n: float(v / sum(values)) for n, v in zip(names, values)}


def parse_growth(text: str) -> float:
    """The growth:frozen ratio ``"1:1"`` as the growth share of the steps (0.5)."""
    parts = text.split(":")
    try:
        grow, frozen = (Fraction(p.strip()) for p in parts)
    except (ValueError, ZeroDivisionError):
        raise ParameterError(f"--growth expects GROWTH:FROZEN such as 1:1, got {text!r}") from None
    if grow <= 0 or frozen < 0:
        raise ParameterError(f"--growth {text!r}: the growth part must be positive and the frozen part >= 0")
    return float(grow / (grow + frozen))


@dataclass(frozen=True)
class DPTSummary:
    output: str
    files: dict[str, str]
    shares: dict[str, float]
    mask_sizes: dict[str, int]
    scope_size: int
    steps: int
    seconds: float
    val: dict[str, MotionMetrics] = field(default_factory=dict)  # each material on the validation split
    probe: dict[str, Any] | None = None
    kept_epoch: dict[str, int] = field(default_factory=dict)  # select: the epoch each material is from
    #   (0 = the pretrained weights, kept because no epoch beat them on the task's validation score)

    def to_dict(self) -> dict[str, Any]:
        out = {k: v for k, v in self.__dict__.items() if k != "val"}
        return out | {"val": {t: m.to_json() for t, m in self.val.items()}}


def dpt_materials(
    base: PathLike,
    output: PathLike,
    spec: DataSpec,
    *,
    allocation: dict[str, float] | str = "50:50",
    growth: float = 0.5,
    epochs: int = 2,
    lr: dict[str, float] | None = None,
    batch_size: int = 64,
    forced_overlap: float = 0.0,
    lam: float = 0.1,
    scope: str = ENCODER_SCOPE,
    outside: str = "own",
    seed: int = 0,
    device: str = "cpu",
    cache_dir: Path | None = None,
    rotate: bool = True,
    progress: bool = True,
    state_path: PathLike | None = None,
    select: bool = False,
) -> DPTSummary:
    """Run DPT from the pretrained ``base`` and write materials, masks and the run log to ``output``.

    ``select``: the fine-tunes' recipe (:meth:`TrainConfig.early_stopping` without stopping, since the DPT
    schedule is fixed): each material is the copy at the epoch end with the best validation score on its
    own task, or the pretrained weights if none beat them. A copy only ever changed coordinates in its own
    mask, so an earlier snapshot keeps the materials disjoint.
    """
    from mergekit_dpt.dpt import DPTTrainer

    start = time.perf_counter()
    shares = parse_ratio(allocation) if isinstance(allocation, str) else allocation
    model = load_model(base, device)  # a bad base fails before the data are built
    frozen = load_model(base, device).requires_grad_(False)
    loaders = build_loaders(spec, batch_size, seed=seed, cache_dir=cache_dir, rotate=rotate, device=device)
    tasks: dict[str, LossFn] = {"plan": functools.partial(plan_loss, frozen=frozen, lam=lam), "pred": pred_loss}
    rates = lr or {"plan": 1e-4, "pred": 1e-4}
    trainer = DPTTrainer(model, tasks, allocation=shares, scope=scope, outside=outside, growth_fraction=growth,
                         forced_overlap=forced_overlap, lr=rates, device=device, seed=seed, progress=progress,
                         groups=None)
    selector = _EpochSelector(trainer, loaders.val) if select else None
    result = trainer.fit(loaders.train, epochs=epochs, state_path=state_path, state_every=50 if state_path else 0,
                         on_step=selector)
    kept = selector.apply(result) if selector is not None else {}
    meta = _motion_metadata(base)
    paths = result.save(output, metadata=meta)
    val = {t: evaluate(result.models[t], loaders.val) for t in result.tasks}
    record = result.record
    return DPTSummary(
        output=str(output), files={k: str(p) for k, p in paths.items()},
        shares={t: float(s) for t, s in trainer.cfg.shares.items()}, mask_sizes=dict(record["mask_sizes"]),
        scope_size=int((record["schedule"] or {}).get("scope_size", 0)), steps=int(record["steps_done"]),
        seconds=time.perf_counter() - start, val=val, probe=record.get("allocation_probe"), kept_epoch=kept,
    )


class _EpochSelector:
    """``on_step`` hook: scores every task copy on its own validation metric at each epoch end and keeps
    the best snapshot (the pretrained weights count as epoch 0)."""

    def __init__(self, trainer: Any, val: Any) -> None:
        self.trainer, self.val = trainer, val
        self.best: dict[str, tuple[float, int, dict[str, Tensor] | None]] = {}
        for task, model in trainer.models.items():
            self.best[task] = (self._score(task, model), 0, None)

    def _score(self, task: str, model: nn.Module) -> float:
        was_training = model.training
        score = val_score(task)(evaluate(model, self.val))
        model.train(was_training)
        return score

    def __call__(self, info: Any) -> None:
        spe = self.trainer.steps_per_epoch
        if not spe or info.step % spe:
            return
        for task, model in self.trainer.models.items():
            score = self._score(task, model)
            if score < self.best[task][0]:
                state = {k: v.detach().to("cpu", copy=True) for k, v in model.state_dict().items()}
                self.best[task] = (score, info.step // spe, state)

    def apply(self, result: Any) -> dict[str, int]:
        """Puts the kept snapshots into ``result`` (materials and models); returns each task's epoch."""
        for task, (_, _epoch, state) in self.best.items():
            chosen = state if state is not None else {k: v.clone() for k, v in result.base.items()}
            result.materials[task] = chosen
            result.models[task].load_state_dict(chosen)
        return {task: epoch for task, (_, epoch, _) in self.best.items()}


def _motion_metadata(base: PathLike) -> dict[str, str]:
    """The base's motion-model metadata, so every material loads with ``load_model``."""
    meta = read_metadata(base)
    return {k: meta[k] for k in (CONFIG_KEY, DATA_KEY, GROUPS_METADATA_KEY) if k in meta}
