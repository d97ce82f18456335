"""mergekit_dpt: merge PyTorch checkpoints, analyse skill conflicts, train disjoint task parameters.

The public API is imported lazily (``import mergekit_dpt`` does not import torch until a name is
used), so the ``dptmerge`` CLI starts fast.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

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

# public name -> module that defines it
_LAZY: dict[str, str] = {
    "open_checkpoint": "mergekit_dpt.io",
    "save_file": "mergekit_dpt.io",
    "CheckpointWriter": "mergekit_dpt.io",
    "TaskVector": "mergekit_dpt.taskvector",
    "extract": "mergekit_dpt.taskvector.extract",
    "analyze": "mergekit_dpt.analysis",
    "AnalysisReport": "mergekit_dpt.analysis",
    "GroupRules": "mergekit_dpt.groups",
    "TieRule": "mergekit_dpt.select",
    "select_topk": "mergekit_dpt.select",
    "topk_mask": "mergekit_dpt.select",
    "merge": "mergekit_dpt.merge",
    "write_merge": "mergekit_dpt.merge",
    "MergeResult": "mergekit_dpt.merge",
    "MethodSpec": "mergekit_dpt.merge",
    "register": "mergekit_dpt.merge",
    "get_method": "mergekit_dpt.merge",
    "learn_mask": "mergekit_dpt.merge.learned_mask",
    "DPTTrainer": "mergekit_dpt.dpt",
    "DPTResult": "mergekit_dpt.dpt",
}

if TYPE_CHECKING:
    from mergekit_dpt.analysis import AnalysisReport, analyze
    from mergekit_dpt.dpt import DPTResult, DPTTrainer
    from mergekit_dpt.groups import GroupRules
    from mergekit_dpt.io import CheckpointWriter, open_checkpoint, save_file
    from mergekit_dpt.merge import MergeResult, MethodSpec, get_method, merge, register, write_merge
    from mergekit_dpt.merge.learned_mask import learn_mask
    from mergekit_dpt.select import TieRule, select_topk, topk_mask
    from mergekit_dpt.taskvector import TaskVector
    from mergekit_dpt.taskvector.extract import extract


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'mergekit_dpt' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])


__all__ = [
    "AnalysisReport",
    "BaseMismatchError",
    "CheckpointError",
    "CheckpointWriter",
    "DPTResult",
    "DPTTrainer",
    "GroupRules",
    "KeyMismatchError",
    "MergeResult",
    "MergekitDPTError",
    "MethodSpec",
    "NonFiniteError",
    "ParameterError",
    "ShapeMismatchError",
    "TaskVector",
    "TieRule",
    "__version__",
    "analyze",
    "extract",
    "get_method",
    "learn_mask",
    "merge",
    "open_checkpoint",
    "register",
    "save_file",
    "select_topk",
    "topk_mask",
    "write_merge",
]
