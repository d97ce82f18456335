"""The study's training stages over the existing APIs, each reporting progress and a summary line.

* :func:`pretrain_base`: joint game-theoretic pretraining (:func:`mergekit_dpt.motion.pipeline.pretrain`);
* :func:`finetune_task`: a plain plan or pred fine-tune (:func:`~mergekit_dpt.motion.pipeline.finetune`);
* :func:`run_dpt`: DPT materials and masks (:func:`mergekit_dpt.motion.dpt_stage.dpt_materials`);
* :func:`joint_train`: PCGrad / CAGrad joint training (:func:`mergekit_dpt.dpt.mtl_train`);
* :func:`joint_reason`: Joint Reasoning on a merged model (:func:`mergekit_dpt.dpt.joint_reasoning`).

Checkpoints go under the workspace's ``work`` folder. A stage whose output exists with the same
*key* (the settings it depends on, in a ``.key`` file beside it) is reused, so an interrupted
``benchmarks/reproduce.py`` continues where it stopped; the demo works in a fresh folder.
Post-pretraining stages all train at a constant learning rate. With ``select_on_val`` (the default) the
plain fine-tunes and the DPT materials follow one recipe: validation after every epoch, each keeps
the epoch with the best score on its own task, or the pretrained weights when no epoch beats them
(the summary line says so); the fine-tunes also stop after ``finetune_patience`` epochs without
progress. PCGrad / CAGrad and JR keep their last epoch.
"""

from __future__ import annotations

import functools
import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from mergekit_dpt.io.owned_files import write_owned
from mergekit_dpt.motion.checkpoint import load_model
from mergekit_dpt.motion.data.samples import MotionLoader, MotionSamples
from mergekit_dpt.motion.data.spec import DataSpec, load_splits, parse_data_spec
from mergekit_dpt.motion.dpt_stage import DPTSummary
from mergekit_dpt.motion.losses import GameLoss, forecaster_step_loss, plan_loss, planner_step_loss, pred_loss
from mergekit_dpt.motion.metrics import MotionMetrics, evaluate
from mergekit_dpt.motion.train import TrainConfig
from mergekit_dpt.study.config import StudyConfig
from mergekit_dpt.study.progress import Reporter, StageHandle, TickingLoader

PRETRAIN_FIELDS = ("model", "data", "n_samples", "stride", "max_neighbours", "batch_size", "pretrain_epochs",
                   "pretrain_lr", "lambda_col", "forecaster_term", "forecaster_lambda", "pretrain_seed")
FINETUNE_FIELDS = ("finetune_epochs", "finetune_lr", "seed", "select_on_val", "finetune_patience")
DPT_FIELDS = ("dpt_epochs", "dpt_lr", "allocation", "growth", "forced_overlap", "seed", "select_on_val")


def make_spec(cfg: StudyConfig, fold: str | None = None) -> DataSpec:
    """The data spec of a config (the simulator's data seed is fixed at 0; training seeds vary)."""
    if cfg.data == "synthetic":
        return parse_data_spec(f"synthetic:n={cfg.n_samples},sim={cfg.sim}", max_neighbours=cfg.max_neighbours)
    return parse_data_spec(cfg.data, fold=fold, stride=cfg.stride, max_neighbours=cfg.max_neighbours)


@dataclass
class Workspace:
    """Where a study runs: its config, data, work folder, device and progress reporter."""

    cfg: StudyConfig
    spec: DataSpec
    work: Path
    reporter: Reporter = field(default_factory=Reporter)
    device: str = "cpu"
    cache_dir: Path | None = None
    notes: dict[str, str] = field(default_factory=dict)  # which weights each fine-tune kept
    _splits: dict[str, MotionSamples] | None = None
    _test: MotionSamples | None = None

    def splits(self) -> dict[str, MotionSamples]:
        if self._splits is None:
            self._splits = load_splits(self.spec, self.cache_dir)
        return self._splits

    def test_samples(self) -> MotionSamples:
        """The test split (every ``test_stride``-th sample); synthetic data with ``n_test``: its own episodes."""
        if self._test is None:
            if self.spec.kind == "synthetic" and self.cfg.n_test:
                self._test = _simulated_test(self.spec, self.cfg.n_test)
            else:
                test = self.splits()["test"]
                self._test = test.subset(np.arange(0, len(test), self.cfg.test_stride))
        return self._test

    def loader(self, split: str, seed: int = 0) -> MotionLoader:
        """``train`` shuffled and rotated from ``seed``; ``val`` in order; ``test`` subsampled by test_stride."""
        samples = self.test_samples() if split == "test" else self.splits()[split]
        train = split == "train"
        return MotionLoader(samples, self.cfg.batch_size if train else 256, shuffle=train, rotate=train, seed=seed,
                            device=self.device)

    def evaluate(self, model: nn.Module, split: str = "test") -> MotionMetrics:
        return evaluate(model.to(self.device), self.loader(split))

    def key(self, names: tuple[str, ...], **extra: Any) -> str:
        values = {n: getattr(self.cfg, n) for n in names}
        record = {"spec": self.spec.to_dict(), "cfg": values, **extra}
        return hashlib.sha256(json.dumps(record, sort_keys=True, default=str).encode()).hexdigest()[:16]


TEST_SEED = 7919  # the simulator's seed of the separate synthetic test set (the splits use seeds from 0)


def _simulated_test(spec: DataSpec, n: int) -> MotionSamples:
    from mergekit_dpt.motion.data.simulator import simulate_samples
    from mergekit_dpt.motion.data.spec import sim_config

    return simulate_samples(n, TEST_SEED, sim_config(spec), spec.radius, spec.max_neighbours)


def _cached(path: Path, key: str) -> bool:
    marker = path.with_name(path.name + ".key")
    return path.exists() and marker.is_file() and marker.read_text().strip() == key


def _mark(path: Path, key: str) -> None:
    write_owned(path.with_name(path.name + ".key"), key + "\n")


def _bar(handle: StageHandle) -> Any:
    def on_batch(epoch: int, i: int, n: int, losses: dict[str, float]) -> None:
        handle.update(i + 1, n, f"epoch {epoch + 1} " + " ".join(f"{k} {v:.3f}" for k, v in losses.items()))

    return on_batch


def _val_line(m: MotionMetrics) -> str:
    return f"val plan ADE {m.plan_ade:.4f}, pred ADE {m.pred_ade:.4f}"


def pretrain_base(ws: Workspace, path: Path) -> Path:
    """Joint pretraining (the study's game setting), reusing ``path`` if it was made with the same key."""
    from mergekit_dpt.motion.model import preset
    from mergekit_dpt.motion.pipeline import pretrain

    cfg, key = ws.cfg, ws.key(PRETRAIN_FIELDS)
    with ws.reporter.stage("pretrain (joint game loss)") as stage:
        if _cached(path, key):
            stage.summary = f"reused {path}"
            return path
        path.parent.mkdir(parents=True, exist_ok=True)
        model_cfg = preset(cfg.model, cues=ws.spec.cues, max_agents=max(64, cfg.max_neighbours + 1))
        train = TrainConfig(epochs=cfg.pretrain_epochs, lr=cfg.pretrain_lr, seed=cfg.pretrain_seed)
        run = pretrain(ws.spec, model_cfg, train, path, game=cfg.game(), batch_size=cfg.batch_size,
                       cache_dir=ws.cache_dir, device=ws.device, on_batch=_bar(stage))
        _mark(path, key)
        stage.summary = (f"{run.n_params:,} parameters, {run.n_train:,} samples x {run.epochs} epochs, "
                         f"best epoch {run.best_epoch + 1}; {_val_line(run.val)}")
    return path


def finetune_task(ws: Workspace, base: Path, task: str, path: Path) -> Path:
    """A plain fine-tune of every parameter on one task (constant lr, last epoch kept)."""
    from mergekit_dpt.motion.pipeline import finetune

    cfg = ws.cfg
    key = ws.key(PRETRAIN_FIELDS + FINETUNE_FIELDS, task=task)
    with ws.reporter.stage(f"fine-tune {task} (seed {cfg.seed})") as stage:
        if _cached(path, key):
            stage.summary = f"reused {path}"
            ws.notes[f"{task} fine-tune"] = "reused"
            return path
        if cfg.select_on_val:
            train = TrainConfig.early_stopping(cfg.finetune_epochs, cfg.finetune_lr, cfg.seed, cfg.finetune_patience)
        else:
            train = TrainConfig(epochs=cfg.finetune_epochs, lr=cfg.finetune_lr, seed=cfg.seed, lr_drop_at=1.0,
                                keep_best=False)
        run = finetune(base, task, train, path, spec=ws.spec, lam=cfg.lambda_col, batch_size=cfg.batch_size,
                       cache_dir=ws.cache_dir, device=ws.device, on_batch=_bar(stage))
        _mark(path, key)
        kept = ws.evaluate(load_model(path, ws.device), "val")
        stage.summary = f"{run.kept}, {run.samples_per_s:.0f} samples/s; {_val_line(kept)}"
        ws.notes[f"{task} fine-tune"] = run.kept
    return path


def run_dpt(ws: Workspace, base: Path, folder: Path, **changes: Any) -> DPTSummary:
    """DPT materials in ``folder`` (allocation / growth / forced_overlap from the config unless changed)."""
    from mergekit_dpt.motion.dpt_stage import dpt_materials, parse_growth, parse_ratio

    cfg = ws.cfg.with_changes(**changes) if changes else ws.cfg
    key = ws.key(PRETRAIN_FIELDS) + "/" + hashlib.sha256(
        json.dumps({n: getattr(cfg, n) for n in DPT_FIELDS}, sort_keys=True).encode()).hexdigest()[:16]
    label = (f"DPT {cfg.allocation} growth {cfg.growth} overlap {cfg.forced_overlap:g} lr {cfg.dpt_lr:g} "
             f"(seed {cfg.seed})")
    run_json = folder / "run.json"
    with ws.reporter.stage(label, bar=False) as stage:
        if _cached(run_json, key) and (folder / "summary.json").is_file():
            summary = _load_dpt_summary(folder)
            stage.summary = f"reused {folder}"
            return summary
        summary = dpt_materials(
            base, folder, ws.spec, allocation=parse_ratio(cfg.allocation), growth=parse_growth(cfg.growth),
            epochs=cfg.dpt_epochs, lr={"plan": cfg.dpt_lr, "pred": cfg.dpt_lr}, batch_size=cfg.batch_size,
            forced_overlap=cfg.forced_overlap, lam=cfg.lambda_col, seed=cfg.seed, device=ws.device,
            cache_dir=ws.cache_dir, progress=ws.reporter.enabled, select=cfg.select_on_val,
        )
        write_owned(folder / "summary.json", json.dumps(summary.to_dict(), indent=2, sort_keys=True) + "\n")
        _mark(run_json, key)
        shares = ", ".join(f"{t} {s:.2f}" for t, s in summary.shares.items())
        stage.summary = f"shares {shares}; {summary.steps} steps" + _kept_line(summary.kept_epoch)
        ws.notes.update({f"DPT {t} material": f"epoch {e}" if e else "the pretrained weights"
                         for t, e in summary.kept_epoch.items()})
    return summary


def _kept_line(kept: dict[str, int]) -> str:
    if not kept:
        return ""
    parts = [f"{t} epoch {e}" if e else f"{t} the pretrained weights (no epoch beat them)" for t, e in kept.items()]
    return "; kept " + ", ".join(parts)


def _load_dpt_summary(folder: Path) -> DPTSummary:
    raw = json.loads((folder / "summary.json").read_text())
    val = {t: MotionMetrics(**m) for t, m in raw.pop("val", {}).items()}
    return DPTSummary(**raw, val=val)


def joint_loss(model: nn.Module, batch: Any, game: GameLoss) -> torch.Tensor:
    """The Joint Reasoning loss: the planner's plus the forecaster's step loss of the game."""
    return planner_step_loss(model, batch, game) + forecaster_step_loss(model, batch, game)


def joint_train(ws: Workspace, base: Path, method: str) -> nn.Module:
    """PCGrad or CAGrad joint training of plan + pred from the pretrained model (same epochs and lr as
    the fine-tunes; tasks: the plan fine-tune loss and the pred fine-tune loss)."""
    from mergekit_dpt.dpt import CAGrad, PCGrad, mtl_train

    cfg = ws.cfg
    model, frozen = load_model(base, ws.device), load_model(base, ws.device).requires_grad_(False)
    tasks: dict[str, Callable[[nn.Module, Any], torch.Tensor]] = {
        "plan": functools.partial(plan_loss, frozen=frozen, lam=cfg.lambda_col), "pred": pred_loss}
    combiner = PCGrad() if method == "pcgrad" else CAGrad()
    loader = ws.loader("train", cfg.seed)
    with ws.reporter.stage(f"{method} joint training (seed {cfg.seed})", total=cfg.mtl_epochs * len(loader)) as stage:
        result = mtl_train(model, tasks, TickingLoader(loader, stage), combiner=combiner, epochs=cfg.mtl_epochs,
                           lr=cfg.finetune_lr, device=ws.device, seed=cfg.seed)
        stage.summary = _val_line(ws.evaluate(result.model, "val"))
    return result.model


def joint_reason(ws: Workspace, model: nn.Module, masks: dict[str, torch.Tensor]) -> nn.Module:
    """JR: train the coordinates no sparse-merge mask selected with :func:`joint_loss`."""
    from mergekit_dpt.dpt import joint_reasoning

    cfg = ws.cfg
    loader = ws.loader("train", cfg.seed)
    loss = functools.partial(joint_loss, game=cfg.game())
    with ws.reporter.stage(f"joint reasoning (seed {cfg.seed})", total=cfg.jr_epochs * len(loader)) as stage:
        result = joint_reasoning(model, [masks], loss, TickingLoader(loader, stage), epochs=cfg.jr_epochs,
                                 lr=cfg.jr_lr, device=ws.device, seed=cfg.seed)
        stage.summary = f"{result.trainable:,} trainable, {result.covered:,} kept; " + _val_line(
            ws.evaluate(result.model, "val"))
    return result.model
