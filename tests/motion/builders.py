"""Builders shared by the motion tests (fixtures live in conftest.py)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from mergekit_dpt.motion.data.samples import MotionBatch
from mergekit_dpt.motion.model import MotionConfig, UnifiedMotionModel

SHARED_ETH_UCY = Path(
    os.environ.get("MERGEKIT_DPT_ETH_UCY", Path(__file__).resolve().parents[3] / "shared" / "data" / "eth_ucy")
)


def line_batch(B: int = 2, A: int = 4, T: int = 21, seed: int = 0) -> MotionBatch:
    """Agents walking straight lines (with a little seeded wiggle), all present, ego-centred at t=8."""
    gen = torch.Generator().manual_seed(seed)
    start = torch.randn(B, A, 1, 2, generator=gen) * 3
    vel = torch.randn(B, A, 1, 2, generator=gen) * 0.5
    t = torch.arange(T, dtype=torch.float32)[None, None, :, None]
    traj = start + vel * t + 0.05 * torch.randn(B, A, T, 2, generator=gen)
    traj = traj - traj[:, :1, 8:9]
    return MotionBatch(traj, torch.ones(B, A, T, dtype=torch.bool))


def cue_batch(batch: MotionBatch, n_joints: int = 3, seed: int = 1) -> MotionBatch:
    gen = torch.Generator().manual_seed(seed)
    B, A = batch.traj.shape[:2]
    return MotionBatch(
        batch.traj,
        batch.valid,
        {"box2d": torch.randn(B, A, 9, 4, generator=gen), "pose2d": torch.randn(B, A, 9, n_joints, 2, generator=gen)},
        {"box2d": torch.ones(B, A, 9, dtype=torch.bool), "pose2d": torch.ones(B, A, 9, n_joints, dtype=torch.bool)},
    )


def randomised(cfg: MotionConfig, seed: int = 0) -> UnifiedMotionModel:
    """A seeded model whose decoder heads are not zero (so outputs depend on every layer)."""
    torch.manual_seed(seed)
    model = UnifiedMotionModel(cfg)
    with torch.no_grad():
        for dec in (model.plan_decoder, model.pred_decoder):
            dec.head.weight.normal_(0.0, 0.5)
    return model.eval()


def require_shared() -> Path:
    if not (SHARED_ETH_UCY / "all_data").is_dir():
        pytest.skip(f"the shared ETH/UCY data are not at {SHARED_ETH_UCY} (set MERGEKIT_DPT_ETH_UCY)")
    return SHARED_ETH_UCY
