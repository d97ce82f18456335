"""Where task vectors read from: checkpoint readers or in-memory dicts, and key/shape checks."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Protocol

import torch

from mergekit_dpt.buffers import Buffers
from mergekit_dpt.errors import KeyMismatchError, format_names

__all__ = ["Buffers", "DictStore", "TensorStore", "check_same_keys", "compute_dtype", "floating_keys", "store_label"]


class TensorStore(Protocol):
    """What a task vector reads from: a checkpoint reader or an in-memory dict wrapper."""

    def keys(self) -> list[str]: ...

    def shape(self, key: str) -> tuple[int, ...]: ...

    def dtype(self, key: str) -> torch.dtype: ...

    def get_tensor(self, key: str, out: torch.Tensor | None = None) -> torch.Tensor: ...


class DictStore:
    """A :class:`TensorStore` over an in-memory mapping (never modified)."""

    def __init__(self, tensors: Mapping[str, torch.Tensor], label: str = "<memory>") -> None:
        self._tensors = dict(tensors)
        self.path = label

    def keys(self) -> list[str]:
        return sorted(self._tensors)

    def shape(self, key: str) -> tuple[int, ...]:
        return tuple(self._tensors[key].shape)

    def dtype(self, key: str) -> torch.dtype:
        return self._tensors[key].dtype

    def get_tensor(self, key: str, out: torch.Tensor | None = None) -> torch.Tensor:
        t = self._tensors[key].detach()
        if out is None:
            return t.clone()
        view = out[: t.numel()].view(t.shape)
        view.copy_(t)
        return view


def store_label(store: object) -> str:
    return str(getattr(store, "path", "<memory>"))


def compute_dtype(*dtypes: torch.dtype) -> torch.dtype:
    """float64 if any input is float64, else float32."""
    return torch.float64 if torch.float64 in dtypes else torch.float32


def floating_keys(store: TensorStore) -> list[str]:
    return [k for k in store.keys() if store.dtype(k).is_floating_point]


def check_same_keys(
    reference: Sequence[str], other: Sequence[str], ref_label: str, other_label: str
) -> None:
    """KeyMismatchError listing what ``other`` lacks and holds extra, relative to ``reference``."""
    ref, oth = set(reference), set(other)
    if ref == oth:
        return
    missing = sorted(ref - oth)
    unexpected = sorted(oth - ref)
    parts = []
    if missing:
        parts.append(f"missing from {other_label}: {format_names(missing)}")
    if unexpected:
        parts.append(f"not in {ref_label}: {format_names(unexpected)}")
    raise KeyMismatchError(
        f"tensor names differ between {ref_label} and {other_label}; " + "; ".join(parts)
        + ". Pass --allow-missing to use only the shared tensors.",
        missing,
        unexpected,
    )
