"""Merging checkpoints: one registry of per-parameter methods, composable steps, a streaming engine.

* :func:`merge` / :func:`write_merge` / :class:`MergeResult`: the Python twin of ``dptmerge merge``;
* :class:`MethodSpec`, :func:`register`, :func:`get_method`, :func:`default_registry`: the registry
  (plugins arrive through the entry-point group ``mergekit_dpt.methods``); a method is
  ``combine(base, deltas, weights, params, stats) -> merged delta`` on plain tensors, plus an
  optional :class:`Request` for whole-model statistics (a :class:`TopK` selection, the majority sign);
* :mod:`.steps`: trim, random_keep, drop_and_rescale, elect_sign, disjoint_merge, stitch, ...;
* :mod:`.recipes`: TOML recipes and mergekit-style YAML;
* :mod:`.learned_mask`: Localize-and-Stitch masks learned from data.
"""

from __future__ import annotations

from mergekit_dpt.merge.api import MergeResult, build_plan, merge, write_merge
from mergekit_dpt.merge.context import TaskTensor, TensorStats
from mergekit_dpt.merge.params import PerTask, param
from mergekit_dpt.merge.plan import MergePlan, ProgressEvent
from mergekit_dpt.merge.registry import (
    ENTRY_POINT_GROUP,
    MethodSpec,
    Registry,
    default_registry,
    get_method,
    method_names,
    register,
)
from mergekit_dpt.merge.stats import Request, TopK
from mergekit_dpt.merge.summary import MergeSummary

__all__ = [
    "ENTRY_POINT_GROUP",
    "MergePlan",
    "MergeResult",
    "MergeSummary",
    "MethodSpec",
    "PerTask",
    "ProgressEvent",
    "Registry",
    "Request",
    "TaskTensor",
    "TensorStats",
    "TopK",
    "build_plan",
    "default_registry",
    "get_method",
    "merge",
    "method_names",
    "param",
    "register",
    "write_merge",
]
