"""The bundled reference unified motion model and everything to train and evaluate it.

* model: :class:`MotionConfig`, :func:`preset` (``paper``, ``small``, ``tiny``), :class:`UnifiedMotionModel`
  (shared encoder, planning decoder for agent 0, prediction decoder for agents 1..N-1), :func:`layer_groups`;
* checkpoints: :func:`save_model`, :func:`load_model` (rebuilds the model from the file alone);
* data: :func:`parse_data_spec`, :class:`DataSpec`, :func:`load_samples`, :func:`build_loaders`,
  :class:`MotionSamples`, :class:`MotionBatch`, :func:`simulate_samples` (the built-in crowd simulator);
* losses ``loss(model, batch) -> scalar``: :func:`plan_loss`, :func:`pred_loss` (fine-tuning),
  :func:`planner_step_loss`, :func:`forecaster_step_loss` (joint pretraining, :class:`GameLoss`),
  and the pieces :func:`ade`, :func:`collision_penalty`, :func:`collision_cost`, :func:`regret`;
* metrics: :func:`evaluate`, :class:`MotionMetrics`, :func:`constant_velocity`;
* training: :func:`fit`, :class:`TrainConfig`, :class:`Step`, :func:`pretrain_steps`, :func:`finetune_steps`.
"""

from __future__ import annotations

from mergekit_dpt.motion.checkpoint import load_model, save_model
from mergekit_dpt.motion.data.samples import MotionBatch, MotionLoader, MotionSamples
from mergekit_dpt.motion.data.simulator import CrowdSimConfig, simulate_samples
from mergekit_dpt.motion.data.spec import DataSpec, Loaders, build_loaders, parse_data_spec
from mergekit_dpt.motion.data.spec import load_splits as load_samples
from mergekit_dpt.motion.losses import (
    GameLoss,
    ade,
    collision_cost,
    collision_penalty,
    forecaster_step_loss,
    plan_loss,
    planner_step_loss,
    pred_loss,
    regret,
)
from mergekit_dpt.motion.metrics import MotionMetrics, constant_velocity, evaluate
from mergekit_dpt.motion.model import MotionConfig, MotionOutput, UnifiedMotionModel, layer_groups, preset
from mergekit_dpt.motion.train import Step, TrainConfig, finetune_steps, fit, pretrain_steps

__all__ = [
    "CrowdSimConfig",
    "DataSpec",
    "GameLoss",
    "Loaders",
    "MotionBatch",
    "MotionConfig",
    "MotionLoader",
    "MotionMetrics",
    "MotionOutput",
    "MotionSamples",
    "Step",
    "TrainConfig",
    "UnifiedMotionModel",
    "ade",
    "build_loaders",
    "collision_cost",
    "collision_penalty",
    "constant_velocity",
    "evaluate",
    "finetune_steps",
    "fit",
    "forecaster_step_loss",
    "layer_groups",
    "load_model",
    "load_samples",
    "parse_data_spec",
    "plan_loss",
    "planner_step_loss",
    "pred_loss",
    "preset",
    "pretrain_steps",
    "regret",
    "save_model",
    "simulate_samples",
]
