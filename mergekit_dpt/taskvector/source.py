"""Streaming a task vector tensor by tensor into reusable buffers (for the selector and analysis)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from mergekit_dpt.errors import NonFiniteError
from mergekit_dpt.taskvector.stores import Buffers, compute_dtype
from mergekit_dpt.taskvector.vector import TaskVector


def check_finite(name: str, values: torch.Tensor, label: str) -> None:
    """NonFiniteError naming the tensor and file when ``values`` holds NaN or Inf."""
    if values.numel() == 0:
        return
    low, high = torch.aminmax(values)  # one reduction; NaN propagates, +-Inf shows at an end
    if math.isfinite(float(low)) and math.isfinite(float(high)):
        return
    nan = int(torch.isnan(values).sum())
    inf = int(torch.isinf(values).sum())
    raise NonFiniteError(
        f"tensor {name!r} of {label} holds {nan} NaN and {inf} Inf values; fix the checkpoint "
        f"or pass --allow-nonfinite to treat them as the largest magnitudes"
    )


class VectorSource:
    """A :class:`~mergekit_dpt.select.TensorSource` over a task vector.

    ``values(name)`` returns a *borrowed* tensor (valid until the next call) computed in float32
    (float64 stays float64); single-difference vectors are read straight into reused buffers.
    """

    def __init__(
        self,
        vector: TaskVector,
        names: Sequence[str] | None = None,
        *,
        label: str = "the task vector",
        finite: bool = True,
    ) -> None:
        self.vector = vector
        self.label = label
        self._names = list(vector.keys() if names is None else names)
        self._finite = finite
        self._checked: set[str] = set()
        self._buffers = Buffers()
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
        return out


__all__ = ["Buffers", "VectorSource", "check_finite", "compute_dtype"]
