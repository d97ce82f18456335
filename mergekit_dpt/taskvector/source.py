"""Streaming a task vector tensor by tensor into reusable buffers (for the selector and analysis)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from mergekit_dpt.checks import check_finite
from mergekit_dpt.devices import CPU, DeviceBuffers
from mergekit_dpt.taskvector.stores import Buffers, compute_dtype
from mergekit_dpt.taskvector.vector import TaskVector


class VectorSource:
    """A :class:`~mergekit_dpt.select.TensorSource` over a task vector.

    ``values(name)`` returns a *borrowed* tensor (valid until the next call) computed in float32
    (float64 stays float64); single-difference vectors are read straight into reused buffers.
    With a CUDA ``device`` the values are read and checked on the CPU, then copied into a reused
    buffer on that device (on the CPU nothing is copied).
    """

    def __init__(
        self,
        vector: TaskVector,
        names: Sequence[str] | None = None,
        *,
        label: str = "the task vector",
        finite: bool = True,
        device: torch.device = CPU,
    ) -> None:
        self.vector = vector
        self.label = label
        self._names = list(vector.keys() if names is None else names)
        self._finite = finite
        self._checked: set[str] = set()
        self._buffers = Buffers()
        self._device = DeviceBuffers(device)
        self._dtypes = {n: vector.compute_dtype(n) for n in self._names}

    def names(self) -> Sequence[str]:
        return self._names

    def dtype(self, name: str) -> torch.dtype:
        return self._dtypes[name]

    def numel(self, name: str) -> int:
        return math.prod(self.vector.shape(name))

    def values(self, name: str) -> torch.Tensor:
        out = self.vector.read_into(name, self._buffers)
        if self._finite and name not in self._checked:
            check_finite(name, out, self.label)
            self._checked.add(name)
        return self._device.upload("values", out)


__all__ = ["Buffers", "VectorSource", "check_finite", "compute_dtype"]
