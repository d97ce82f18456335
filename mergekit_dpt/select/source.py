"""What the selector reads: named floating tensors, streamed one at a time."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Protocol, runtime_checkable

import torch


@runtime_checkable
class TensorSource(Protocol):
    """Named floating tensors read one at a time, in the order of ``names()``.

    ``values(name)`` may return a borrowed tensor that is only valid until the next call, so that
    file-backed sources can reuse one buffer; the selector never keeps it.
    """

    def names(self) -> Sequence[str]: ...

    def dtype(self, name: str) -> torch.dtype: ...

    def numel(self, name: str) -> int: ...

    def values(self, name: str) -> torch.Tensor: ...


class MappingSource:
    """A :class:`TensorSource` over an in-memory mapping (gradients, a state dict)."""

    def __init__(self, tensors: Mapping[str, torch.Tensor], names: Sequence[str] | None = None) -> None:
        self._tensors = tensors
        self._names = list(tensors) if names is None else list(names)

    def names(self) -> Sequence[str]:
        return self._names

    def dtype(self, name: str) -> torch.dtype:
        return self._tensors[name].dtype

    def numel(self, name: str) -> int:
        return self._tensors[name].numel()

    def values(self, name: str) -> torch.Tensor:
        return self._tensors[name].detach()


class SubsetSource:
    """The tensors of ``source`` whose names are in ``names`` (in that order)."""

    def __init__(self, source: TensorSource, names: Sequence[str]) -> None:
        self._source = source
        self._names = list(names)

    def names(self) -> Sequence[str]:
        return self._names

    def dtype(self, name: str) -> torch.dtype:
        return self._source.dtype(name)

    def numel(self, name: str) -> int:
        return self._source.numel(name)

    def values(self, name: str) -> torch.Tensor:
        return self._source.values(name)


Eligibility = Mapping[str, torch.Tensor] | Callable[[str], "torch.Tensor | None"] | None


def as_source(tensors: TensorSource | Mapping[str, torch.Tensor]) -> TensorSource:
    """Wrap a mapping as a source; pass sources through."""
    if isinstance(tensors, TensorSource):
        return tensors
    return MappingSource(tensors)


def eligible_of(eligible: Eligibility, name: str) -> torch.Tensor | None:
    """The bool mask of coordinates that may be selected in ``name`` (None = all)."""
    if eligible is None:
        return None
    if callable(eligible) and not isinstance(eligible, Mapping):
        return eligible(name)
    return eligible.get(name)
