"""Fixtures of the motion tests."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch

from mergekit_dpt.motion.model import UnifiedMotionModel, preset
from tests.motion.builders import randomised


@pytest.fixture
def tiny() -> UnifiedMotionModel:
    return randomised(preset("tiny"))


@pytest.fixture
def tiny_cues() -> UnifiedMotionModel:
    return randomised(preset("tiny", cues=("box2d", "pose2d"), n_joints=3))


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """One intra-op thread: the tiny models here run several times faster so on a shared 2-core box."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
