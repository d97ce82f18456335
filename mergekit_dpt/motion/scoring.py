"""Validation scores of merged motion models, for ``dptmerge merge --k auto --score motion``.

The score of a merged state dict is ``plan ADE / base plan ADE + pred ADE / base pred ADE`` on a split
of the data the base was trained on (validation by default): both tasks count equally whatever their
scale, and the base model scores 2. Lower is better.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.motion.checkpoint import load_model
from mergekit_dpt.motion.data.samples import MotionLoader
from mergekit_dpt.motion.data.spec import DataSpec, load_splits
from mergekit_dpt.motion.metrics import MotionMetrics, evaluate

Score = Callable[[Mapping[str, torch.Tensor]], float]


def relative_score(metrics: MotionMetrics, reference: MotionMetrics) -> float:
    """Plan and prediction ADE relative to a reference model's (2.0 = as good as the reference).

    A task the data cannot score (no valid step, so the reference's error is NaN or 0) counts as 1.
    """
    return _relative(metrics.plan_ade, reference.plan_ade) + _relative(metrics.pred_ade, reference.pred_ade)


def _relative(value: float, reference: float) -> float:
    if not math.isfinite(reference) or reference == 0:
        return 1.0
    return value / reference


def model_scorer(base: str | os.PathLike[str], spec: DataSpec | None = None, *, split: str = "val",
                 batch_size: int = 128, cache_dir: Path | None = None) -> Score:
    """A score of state dicts of the model architecture stored in ``base``, on ``split``."""
    from mergekit_dpt.motion.pipeline import spec_of

    data = spec or spec_of(base)
    samples = load_splits(data, cache_dir)
    if split not in samples:
        raise ParameterError(f"unknown split {split!r} for the motion score; choose one of {sorted(samples)}")
    loader = MotionLoader(samples[split], batch_size)
    model = load_model(base)
    reference = evaluate(model, loader)

    def score(state: Mapping[str, torch.Tensor]) -> float:
        model.load_state_dict(dict(state))
        return relative_score(evaluate(model, loader), reference)

    return score


def merge_scorer(base: Any, inputs: Sequence[Any], *, split: str = "val") -> Score:
    """The motion score for a merge of ``inputs`` onto ``base`` (a motion checkpoint path)."""
    if not isinstance(base, (str, os.PathLike)):
        raise ParameterError("--score motion needs --base to be a motion model checkpoint file")
    return model_scorer(base, split=split)


def scorer_entry(base: Any, inputs: Sequence[Any], option: str) -> Score:
    """The ``mergekit_dpt.scorers`` entry point ``motion``: ``--score motion[:SPLIT]`` (default split: val)."""
    return merge_scorer(base, inputs, split=option or "val")
