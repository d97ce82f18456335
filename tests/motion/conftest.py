"""Fixtures of the motion tests."""

from __future__ import annotations

import pytest

from mergekit_dpt.motion.model import UnifiedMotionModel, preset
from tests.helpers import one_torch_thread  # noqa: F401  (autouse)
from tests.motion.builders import randomised


@pytest.fixture
def tiny() -> UnifiedMotionModel:
    return randomised(preset("tiny"))


@pytest.fixture
def tiny_cues() -> UnifiedMotionModel:
    return randomised(preset("tiny", cues=("box2d", "pose2d"), n_joints=3))

