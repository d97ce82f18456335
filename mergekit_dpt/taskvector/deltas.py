"""The one delta model: where a task's delta tau = theta_task - theta_0 comes from, tensor by tensor.

Every input of ``merge``, ``analyze`` and ``extract`` is read through one :class:`DeltaSource`:

* :class:`FinetunedDelta` -- a fine-tuned checkpoint minus the base;
* :class:`StoredDelta` -- a store whose tensors *are* deltas: a task-vector file, an in-memory dict,
  a PEFT adapter's lazy store (:mod:`mergekit_dpt.adapters`);
* :class:`ZeroDelta` -- the base itself, the reference point of a base-less merge;
* :class:`~mergekit_dpt.taskvector.vector.VectorDelta` -- a :class:`~mergekit_dpt.taskvector.TaskVector`
  (a lazy linear combination of delta sources, so arithmetic on task vectors stays free).

A new kind of input is one more class with these methods; nothing downstream branches on kinds.
Values are computed in float32 (float64 stays float64): :func:`~.stores.compute_dtype` of
:meth:`DeltaSource.dtypes`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import torch

from mergekit_dpt.taskvector.stores import Buffers, TensorStore, compute_dtype, floating_keys, store_label

_WIDE = (torch.float32, torch.float64)


class DeltaSource(Protocol):
    """One task's delta, read one tensor at a time."""

    kind: str  # for provenance records and messages only: "finetuned" | "stored" | "vector" | "reference"

    @property
    def label(self) -> str: ...  # the file (or "<state dict 0>") for messages

    @property
    def store(self) -> Any: ...  # the checkpoint read key by key (read ahead by the engine); None in memory

    @property
    def finetuned(self) -> Any: ...  # the full fine-tuned weights, when the delta is stored - base; else None

    def keys(self) -> Sequence[str]: ...  # the floating tensors it has a delta for

    def shape(self, key: str) -> tuple[int, ...]: ...

    def dtypes(self, key: str) -> tuple[torch.dtype, ...]: ...  # what the value is computed from

    def value(self, key: str) -> torch.Tensor: ...  # a fresh tensor in the compute dtype and the key's shape

    def read_into(self, key: str, buffers: Buffers) -> torch.Tensor: ...  # borrowed (valid until the next read)

    def delta_into(self, key: str, out: torch.Tensor, base: torch.Tensor,
                   stored: torch.Tensor | None = None) -> torch.Tensor: ...  # flat, into out (or stored)

    def read_range(self, key: str, start: int, stop: int, base: TensorStore) -> torch.Tensor | None: ...

    def files(self) -> list[Path]: ...

    def close(self) -> None: ...


def _stored_into(store: Any, key: str, out: torch.Tensor, stored: torch.Tensor | None,
                 buffers: Buffers) -> torch.Tensor:
    """``store[key]`` flat in ``out``'s dtype: the prefetched tensor itself when its dtype fits."""
    if stored is None:
        if store.dtype(key) == out.dtype:
            return store.get_tensor(key, out=out).reshape(-1)
        stage = buffers.get("stage", out.numel(), store.dtype(key))
        stored = store.get_tensor(key, out=stage).reshape(-1)
    if stored.dtype == out.dtype:
        return stored
    return out.copy_(stored)


class _StoreBacked:
    """What the file-backed sources share: a store read key by key."""

    kind = "stored"

    def __init__(self, store: Any, label: str | None = None) -> None:
        self._store = store
        self._label = label or store_label(store)
        self._buffers = Buffers()  # staging for casts (reused: fresh allocations page-fault)

    @property
    def label(self) -> str:
        return self._label

    @property
    def store(self) -> Any:
        return self._store

    @property
    def finetuned(self) -> Any:
        return None

    def shape(self, key: str) -> tuple[int, ...]:
        return tuple(self._store.shape(key))

    def files(self) -> list[Path]:
        return list(self._store.files)

    def close(self) -> None:
        self._store.close()


class StoredDelta(_StoreBacked):
    """A store whose floating tensors are the delta (a task-vector file, an adapter, a dict)."""

    def keys(self) -> list[str]:
        return floating_keys(self._store)

    def dtypes(self, key: str) -> tuple[torch.dtype, ...]:
        return (self._store.dtype(key),)

    def value(self, key: str) -> torch.Tensor:
        t = self._store.get_tensor(key)
        return t.to(compute_dtype(t.dtype))

    def read_into(self, key: str, buffers: Buffers) -> torch.Tensor:
        dtype = self._store.dtype(key)
        if dtype not in _WIDE:
            return self.value(key)
        return self._store.get_tensor(key, out=buffers.get("a", math.prod(self.shape(key)), dtype))

    def delta_into(self, key: str, out: torch.Tensor, base: torch.Tensor,
                   stored: torch.Tensor | None = None) -> torch.Tensor:
        return _stored_into(self._store, key, out, stored, self._buffers)

    def read_range(self, key: str, start: int, stop: int, base: TensorStore) -> torch.Tensor:
        values: torch.Tensor = self._store.read_range(key, start, stop)
        return values.to(compute_dtype(values.dtype))


class FinetunedDelta(_StoreBacked):
    """tau = finetuned - base over the floating tensors both hold."""

    kind = "finetuned"

    def __init__(self, finetuned: Any, base: Any, label: str | None = None) -> None:
        super().__init__(finetuned, label)
        self._base = base

    @property
    def finetuned(self) -> Any:
        return self._store

    @property
    def base(self) -> Any:
        return self._base

    def keys(self) -> list[str]:
        return sorted(set(floating_keys(self._base)) & set(floating_keys(self._store)))

    def dtypes(self, key: str) -> tuple[torch.dtype, ...]:
        return (self._store.dtype(key), self._base.dtype(key))

    def value(self, key: str) -> torch.Tensor:
        ft, base = self._store.get_tensor(key), self._base.get_tensor(key)
        wide = compute_dtype(ft.dtype, base.dtype)
        return ft.to(wide) - base.to(wide)

    def read_into(self, key: str, buffers: Buffers) -> torch.Tensor:
        dtype = self._base.dtype(key)
        if not self._store.dtype(key) == dtype in _WIDE:
            return self.value(key)
        n = math.prod(self.shape(key))
        ft = self._store.get_tensor(key, out=buffers.get("a", n, dtype))
        base = self._base.get_tensor(key, out=buffers.get("b", n, dtype))
        return torch.sub(ft, base, out=ft)

    def delta_into(self, key: str, out: torch.Tensor, base: torch.Tensor,
                   stored: torch.Tensor | None = None) -> torch.Tensor:
        return _stored_into(self._store, key, out, stored, self._buffers).sub_(base)

    def read_range(self, key: str, start: int, stop: int, base: TensorStore) -> torch.Tensor:
        values = self._store.read_range(key, start, stop)
        below = (self._base if base is None else base).read_range(key, start, stop)  # type: ignore[attr-defined]
        wide = compute_dtype(values.dtype, below.dtype)
        return values.to(wide) - below.to(wide)

    def close(self) -> None:
        self._store.close()  # the base is closed by whoever opened it


class ZeroDelta(_StoreBacked):
    """The base itself as the first input of a base-less merge: its delta is zero."""

    kind = "reference"

    @property
    def store(self) -> Any:
        return None  # nothing to read ahead

    def keys(self) -> list[str]:
        return floating_keys(self._store)

    def dtypes(self, key: str) -> tuple[torch.dtype, ...]:
        return (self._store.dtype(key),)

    def value(self, key: str) -> torch.Tensor:
        return torch.zeros(self.shape(key), dtype=compute_dtype(self._store.dtype(key)))

    def read_into(self, key: str, buffers: Buffers) -> torch.Tensor:
        return self.value(key)

    def delta_into(self, key: str, out: torch.Tensor, base: torch.Tensor,
                   stored: torch.Tensor | None = None) -> torch.Tensor:
        return out.zero_()

    def read_range(self, key: str, start: int, stop: int, base: TensorStore) -> torch.Tensor:
        return torch.zeros(stop - start, dtype=compute_dtype(self._store.dtype(key)))

    def files(self) -> list[Path]:
        return []  # its store is the base, listed as the base

    def close(self) -> None:
        return None  # the base is closed by whoever opened it


__all__ = ["DeltaSource", "FinetunedDelta", "StoredDelta", "ZeroDelta"]
