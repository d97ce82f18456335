"""mergekit_dpt: merge PyTorch checkpoints, analyse skill conflicts, train disjoint task parameters."""

from __future__ import annotations

from mergekit_dpt.errors import (
    BaseMismatchError,
    CheckpointError,
    KeyMismatchError,
    MergekitDPTError,
    NonFiniteError,
    ParameterError,
    ShapeMismatchError,
)
from mergekit_dpt.provenance import tool_version

__version__ = tool_version()

__all__ = [
    "BaseMismatchError",
    "CheckpointError",
    "KeyMismatchError",
    "MergekitDPTError",
    "NonFiniteError",
    "ParameterError",
    "ShapeMismatchError",
    "__version__",
]
