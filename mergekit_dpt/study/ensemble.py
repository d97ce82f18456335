"""The Ensemble baseline of the DPT paper: the average of two models' outputs.

``Ensemble(plan_model, pred_model)`` runs both fine-tuned models on the same batch and returns the
mean of their plans and the mean of their predictions (weights 1/2 each, as "output average" in the
paper's Table 1). It holds both models, so it costs two forward passes and twice the parameters.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.motion.data.samples import MotionBatch
from mergekit_dpt.motion.model import MotionOutput


class Ensemble(nn.Module):
    """Averages the plan and pred outputs of its members (optionally weighted)."""

    def __init__(self, members: Sequence[nn.Module], weights: Sequence[float] | None = None) -> None:
        super().__init__()
        if len(members) < 2:
            raise ParameterError(f"an ensemble needs at least two models, got {len(members)}")
        w = [1.0 / len(members)] * len(members) if weights is None else [float(x) for x in weights]
        if len(w) != len(members) or any(x < 0 for x in w) or abs(sum(w) - 1.0) > 1e-9:
            raise ParameterError(f"ensemble weights must be {len(members)} non-negative numbers summing to 1, got {w}")
        self.members = nn.ModuleList(members)
        self.weights = w
        self.config = getattr(members[0], "config", None)  # obs_len / fut_len for the metrics

    def forward(self, batch: MotionBatch) -> MotionOutput:
        outs = [m(batch) for m in self.members]
        plan = torch.stack([o.plan for o in outs])  # (M, B, F, 2)
        pred = torch.stack([o.pred for o in outs])  # (M, B, A-1, F, 2)
        w = plan.new_tensor(self.weights)
        return MotionOutput((w[:, None, None, None] * plan).sum(0), (w[:, None, None, None, None] * pred).sum(0))
