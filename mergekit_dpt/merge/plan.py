"""What a merge runs on: the validated :class:`MergePlan`, and the progress events of its passes."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from mergekit_dpt.devices import CPU
from mergekit_dpt.io import TensorInfo
from mergekit_dpt.merge.reading import InputSet
from mergekit_dpt.merge.registry import MethodSpec
from mergekit_dpt.merge.stats import Request

DTYPES: dict[str, torch.dtype | None] = {
    "same": None, "float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16,
    "float64": torch.float64,
}


@dataclass(frozen=True)
class ProgressEvent:
    """Where a merge is: bytes and tensors done in the current stage."""

    stage: str  # "statistics" | "sums" | "merging"
    done: int
    total: int
    tensors: int
    tensors_total: int


Progress = Callable[[ProgressEvent], None]
TensorParams = Callable[[str], tuple[Any, tuple[float, ...]]]
"""Per-tensor parameters: tensor name -> (parsed params, weights), for configs whose values vary by tensor."""


@dataclass(frozen=True)
class MergePlan:
    """Everything a merge needs, validated; files are open."""

    spec: MethodSpec
    params: Any
    weights: tuple[float, ...]
    seed: int
    inputs: InputSet
    dtype: str = "same"
    tensor_params: TensorParams | None = None  # None: ``params`` and ``weights`` hold for every tensor
    device: torch.device = CPU  # where tensors are computed (parsed by devices.parse_device)

    def for_tensor(self, key: str) -> tuple[Any, tuple[float, ...]]:
        """The parameters and weights of tensor ``key``."""
        if self.tensor_params is None:
            return self.params, self.weights
        return self.tensor_params(key)

    def output_dtype(self, key: str) -> torch.dtype:
        stored = self.inputs.base.dtype(key)
        forced = DTYPES[self.dtype]
        return forced if forced is not None and stored.is_floating_point else stored

    def request(self) -> Request:
        return self.spec.request(self.params, self.inputs.num_tasks)

    def output_specs(self) -> list[TensorInfo]:
        return [TensorInfo(k, self.inputs.shape(k), self.output_dtype(k)) for k in self.inputs.output_keys()]


class Meter:
    """Turns byte counts into ProgressEvents for one stage."""

    def __init__(self, progress: Progress | None, stage: str, total: int, tensors_total: int) -> None:
        self.progress, self.stage, self.total, self.tensors_total = progress, stage, total, tensors_total
        self.done = self.tensors = 0

    def __call__(self, nbytes: int, tensors: int = 1) -> None:
        self.done += nbytes
        self.tensors += tensors
        if self.progress is not None:
            self.progress(ProgressEvent(self.stage, self.done, max(self.total, self.done), self.tensors,
                                        max(self.tensors_total, self.tensors)))


def pass_bytes(inputs: InputSet) -> int:
    return sum(inputs.base_nbytes(k) + sum(inputs.task_nbytes(t, k) for t in range(inputs.num_tasks))
               for k in inputs.keys)
