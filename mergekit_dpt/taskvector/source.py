"""Streaming a task vector tensor by tensor into reusable buffers (for the selector and analysis)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from mergekit_dpt.checks import all_finite, check_finite
from mergekit_dpt.devices import CPU, DeviceBuffers
from mergekit_dpt.taskvector.stores import Buffers, TensorStore, compute_dtype
from mergekit_dpt.taskvector.vector import TaskVector


class VectorSource:
    """A :class:`~mergekit_dpt.select.TensorSource` over a task vector.

    ``values(name)`` returns a *borrowed* tensor (valid until the next call) computed in float32
    (float64 stays float64); single-difference vectors are read straight into reused buffers.
    With a CUDA ``device`` the values are read and checked on the CPU, then copied into a reused
    buffer on that device (on the CPU nothing is copied).

    :meth:`read` and :meth:`read_range` are the same on the CPU with an explicit buffer ``slot``
    (values of different slots stay valid together: a reader thread fills one while another is in
    use) and no upload; ``base`` is the checkpoint a fine-tune's difference is taken against.
    """

    def __init__(
        self,
        vector: TaskVector,
        names: Sequence[str] | None = None,
        *,
        label: str = "the task vector",
        finite: bool = True,
        device: torch.device = CPU,
        base: TensorStore | None = None,
    ) -> None:
        self.vector = vector
        self.label = label
        self.device = device
        self._names = list(vector.keys() if names is None else names)
        self._finite = finite
        self._base = base
        self._checked: set[tuple[str, int]] = set()
        self._slots: dict[int, Buffers] = {}
        self._device = DeviceBuffers(device)
        self._dtypes = {n: vector.compute_dtype(n) for n in self._names}
        self._whole: tuple[str, torch.Tensor] | None = None  # the last tensor read whole for ranges

    def names(self) -> Sequence[str]:
        return self._names

    def dtype(self, name: str) -> torch.dtype:
        return self._dtypes[name]

    def numel(self, name: str) -> int:
        return math.prod(self.vector.shape(name))

    def values(self, name: str) -> torch.Tensor:
        return self._device.upload("values", self.read(name))

    def read(self, name: str, slot: int = 0) -> torch.Tensor:
        """tau[name] on the CPU in the buffers of ``slot`` (borrowed until that slot's next read)."""
        buffers = self._slots.setdefault(slot, Buffers())
        out = self.vector.read_into(name, buffers)
        self._check(name, 0, out)
        return out

    def read_range(self, name: str, start: int, stop: int, slot: int = 0) -> torch.Tensor:
        """Flat entries ``[start, stop)`` of tau[name] on the CPU, read without the rest where the
        inputs allow it (a file, a fine-tune, an adapter); else from the whole tensor, kept while
        ranges of the same tensor follow."""
        part = self.vector.read_range(name, start, stop, self._base)
        if part is None:
            if self._whole is None or self._whole[0] != name:
                self._whole = None
                self._whole = (name, self.vector[name].reshape(-1))
            part = self._whole[1][start:stop]
        part = part.to(self._dtypes[name])
        self._check(name, start, part)
        return part

    def _check(self, name: str, start: int, values: torch.Tensor) -> None:
        if not self._finite or (name, start) in self._checked:
            return
        if not all_finite(values):
            check_finite(name, self.vector[name], self.label)  # the message counts the whole tensor
        self._checked.add((name, start))


__all__ = ["Buffers", "VectorSource", "check_finite", "compute_dtype"]
