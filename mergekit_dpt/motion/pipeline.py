"""The paper's stages as functions that read and write checkpoint files: pretrain, finetune, evaluate.

The CLI (``dptmerge motion``) only parses options, calls these and renders what they return.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from mergekit_dpt.errors import CheckpointError, DataError, ParameterError
from mergekit_dpt.motion.checkpoint import load_model, model_config, read_metadata, save_model, training_data
from mergekit_dpt.motion.data.samples import MotionLoader
from mergekit_dpt.motion.data.spec import DataSpec, Loaders, build_loaders, load_splits
from mergekit_dpt.motion.losses import GameLoss
from mergekit_dpt.motion.metrics import MotionMetrics, constant_velocity, evaluate
from mergekit_dpt.motion.model import MotionConfig, UnifiedMotionModel
from mergekit_dpt.motion.train import (
    BatchHook,
    EpochHook,
    TrainConfig,
    TrainResult,
    finetune_steps,
    fit,
    pretrain_steps,
    val_score,
)

PathLike = str | os.PathLike[str]


@dataclass(frozen=True)
class RunSummary:
    stage: str  # "pretrain", "finetune-plan" or "finetune-pred"
    output: str
    data: str
    n_params: int
    n_train: int
    epochs: int
    best_epoch: int
    train_seconds: float
    samples_per_s: float  # training samples per second (each pretraining sample takes two steps)
    wall_seconds: float
    val: MotionMetrics
    kept: str = ""  # which weights were kept and why (TrainResult.describe)

    def to_dict(self) -> dict[str, Any]:
        out = {k: v for k, v in self.__dict__.items() if k != "val"}
        return out | {"val": self.val.to_json()}


def check_device(device: str) -> str:
    if device not in ("cpu", "cuda"):
        raise ParameterError(f"device must be 'cpu' or 'cuda', got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise ParameterError("--device cuda was asked for but torch sees no CUDA device; use --device cpu")
    return device


def pretrain(
    spec: DataSpec,
    model_cfg: MotionConfig,
    train_cfg: TrainConfig,
    output: PathLike,
    *,
    game: GameLoss = GameLoss(),
    batch_size: int = 64,
    cache_dir: Path | None = None,
    device: str = "cpu",
    rotate: bool = True,
    on_batch: BatchHook | None = None,
    on_epoch: EpochHook | None = None,
) -> RunSummary:
    """Joint pretraining with the game-theoretic alternating loss from a seeded initialisation."""
    start = time.perf_counter()
    loaders = build_loaders(spec, batch_size, seed=train_cfg.seed, cache_dir=cache_dir, rotate=rotate,
                            device=check_device(device))
    torch.manual_seed(train_cfg.seed)
    model = UnifiedMotionModel(model_cfg).to(device)
    result = fit(model, pretrain_steps(model, game), loaders.train, loaders.val, train_cfg,
                 val_score(None), on_batch, on_epoch)
    record = _record("pretrain", spec, train_cfg, result, game=asdict(game), batch_size=batch_size)
    save_model(model, output, data=spec.to_dict(), **record)
    return _summary("pretrain", output, spec, model, loaders, train_cfg, result, start)


def finetune(
    base: PathLike,
    task: str,
    train_cfg: TrainConfig,
    output: PathLike,
    *,
    spec: DataSpec | None = None,
    lam: float = 0.1,
    batch_size: int = 64,
    cache_dir: Path | None = None,
    device: str = "cpu",
    rotate: bool = True,
    on_batch: BatchHook | None = None,
    on_epoch: EpochHook | None = None,
) -> RunSummary:
    """Fine-tune a pretrained model on one task into a material model (``plan`` or ``pred``).

    ``plan``: ADE + lambda * regret against the frozen base model's predictions; ``pred``: pure ADE.
    The data default to those the base was trained on.
    """
    start = time.perf_counter()
    spec = spec or spec_of(base)
    model = load_model(base, check_device(device))  # a bad base fails before the data are built
    frozen = load_model(base, device).requires_grad_(False) if task == "plan" else None
    loaders = build_loaders(spec, batch_size, seed=train_cfg.seed, cache_dir=cache_dir, rotate=rotate,
                            device=device)
    torch.manual_seed(train_cfg.seed)
    result = fit(model, finetune_steps(model, task, frozen, lam), loaders.train, loaders.val, train_cfg,
                 val_score(task), on_batch, on_epoch)
    stage = f"finetune-{task}"
    record = _record(stage, spec, train_cfg, result, base=str(base), lam=lam, batch_size=batch_size)
    save_model(model, output, data=spec.to_dict(), protect=[base], **record)
    return _summary(stage, output, spec, model, loaders, train_cfg, result, start)


def spec_of(path: PathLike) -> DataSpec:
    """The data spec a motion-model checkpoint was trained on (from its metadata)."""
    meta = read_metadata(path)
    model_config(meta, path)  # a file that is no motion model says so, not "no training data"
    raw = training_data(meta, path)
    if raw is None:
        raise DataError(f"{path} records no training data; pass --data")
    try:
        spec = DataSpec.from_dict(raw)
    except DataError as exc:
        raise CheckpointError(f"{path}: its recorded training data are unreadable ({exc}); pass --data") from None
    if spec.path and not Path(spec.path).is_dir():
        raise DataError(f"{path} was trained on {spec.path}, which is not there any more; pass --data")
    return spec


def evaluate_models(
    paths: Sequence[PathLike],
    spec: DataSpec | None = None,
    *,
    split: str = "test",
    batch_size: int = 64,
    cache_dir: Path | None = None,
    device: str = "cpu",
    baseline: bool = True,
) -> list[tuple[str, MotionMetrics]]:
    """Metrics of each model on one split (rows named by file), then the constant-velocity row."""
    if not paths and spec is None:
        raise DataError("nothing to evaluate: give model files or --data for the constant-velocity baseline")
    spec = spec or spec_of(paths[0])
    models = [(str(p), load_model(p, check_device(device))) for p in paths]  # bad files fail before the data
    samples = load_splits(spec, cache_dir)
    if split not in samples:
        raise ParameterError(f"unknown split {split!r}; choose one of {sorted(samples)}")
    loader = MotionLoader(samples[split], batch_size, device=device)
    rows = [(name, evaluate(model, loader)) for name, model in models]
    if baseline:
        rows.append(("constant velocity", evaluate(constant_velocity, loader)))
    return rows


def _record(stage: str, spec: DataSpec, cfg: TrainConfig, result: TrainResult, **extra: Any) -> dict[str, Any]:
    return {
        "stage": stage,
        "seed": cfg.seed,
        "train": {"epochs": cfg.epochs, "lr": cfg.lr, "betas": list(cfg.betas), "grad_clip": cfg.grad_clip,
                  "lr_drop_at": cfg.lr_drop_at, "keep_best": cfg.keep_best, "best_epoch": result.best_epoch,
                  "score_start": cfg.score_start, "patience": cfg.patience, "epochs_run": len(result.history),
                  "kept_start": result.kept_start},
        "data_spec": spec.describe(),
        **extra,
    }


def _summary(stage: str, output: PathLike, spec: DataSpec, model: UnifiedMotionModel, loaders: Loaders,
             cfg: TrainConfig, result: TrainResult, start: float) -> RunSummary:
    return RunSummary(
        stage=stage,
        output=str(output),
        data=spec.describe(),
        n_params=model.num_params(),
        n_train=len(loaders.train.samples),
        epochs=cfg.epochs,
        best_epoch=result.best_epoch,
        train_seconds=result.train_seconds,
        samples_per_s=result.samples_per_s,
        wall_seconds=time.perf_counter() - start,
        val=result.best.val,
        kept=result.describe(),
    )
