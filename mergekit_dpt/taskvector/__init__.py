"""Task vectors (tau = finetuned - base): the value object, its stores and streaming sources."""

from mergekit_dpt.taskvector.stores import DictStore, TensorStore, check_same_keys, compute_dtype
from mergekit_dpt.taskvector.vector import AppliedModel, TaskVector

__all__ = ["AppliedModel", "DictStore", "TaskVector", "TensorStore", "check_same_keys", "compute_dtype"]
