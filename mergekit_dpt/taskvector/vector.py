"""Task vectors: tau = finetuned - base, as an immutable value object.

A :class:`TaskVector` is a lazy linear combination of *terms*, each either a difference of two
checkpoints (``finetuned - base``) or a stored vector (a task-vector file, or an in-memory dict).
Nothing is read until a tensor is asked for, and then one tensor at a time, so arithmetic on
vectors of any size is free::

    tv = TaskVector.from_checkpoints("base.safetensors", "plan.safetensors")
    both = sum([tv_plan, tv_pred])          # sum() works (0 + tv is tv)
    merged = (0.5 * both).apply_to(base)    # a lazy state dict: base + 0.5 * both
    (tv_plan - tv_pred).save("diff.safetensors")

Only floating tensors take part; integer and bool tensors (``num_batches_tracked``, masks) are left
out of the vector and taken from the base by :meth:`TaskVector.apply_to`. Values are computed in
float32 (float64 stays float64).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from mergekit_dpt.checks import check_shape
from mergekit_dpt.errors import KeyMismatchError, format_names
from mergekit_dpt.taskvector.deltas import DeltaSource, FinetunedDelta, StoredDelta
from mergekit_dpt.taskvector.stores import (
    Buffers,
    DictStore,
    TensorStore,
    check_same_keys,
    compute_dtype,
    floating_keys,
    store_label,
)

_Term = tuple[float, "DeltaSource"]


class TaskVector:
    """An immutable, lazy task vector over a fixed set of floating tensor names."""

    __slots__ = ("_keys", "_shapes", "_terms", "info")

    def __init__(
        self,
        terms: Sequence[_Term],
        keys: Sequence[str],
        shapes: Mapping[str, tuple[int, ...]],
        info: Mapping[str, Any] | None = None,
    ) -> None:
        self._terms: tuple[_Term, ...] = tuple(terms)
        self._keys: tuple[str, ...] = tuple(sorted(keys))
        self._shapes: dict[str, tuple[int, ...]] = dict(shapes)
        self.info: dict[str, Any] = dict(info or {})

    # construction ----------------------------------------------------------------------------
    @classmethod
    def from_stores(
        cls, base: TensorStore, finetuned: TensorStore, keys: Sequence[str] | None = None
    ) -> TaskVector:
        """tau = finetuned - base over the floating tensors (strict key and shape matching)."""
        b_label, f_label = store_label(base), store_label(finetuned)
        if keys is None:
            check_same_keys(base.keys(), finetuned.keys(), b_label, f_label)
            keys = floating_keys(base)
        for key in keys:
            check_shape(key, finetuned.shape(key), base.shape(key), f_label, b_label)
        shapes = {k: base.shape(k) for k in keys}
        return cls([(1.0, FinetunedDelta(finetuned, base))], keys, shapes, {"base": b_label, "finetuned": f_label})

    @classmethod
    def from_state_dicts(
        cls, base: Mapping[str, torch.Tensor], finetuned: Mapping[str, torch.Tensor]
    ) -> TaskVector:
        return cls.from_stores(DictStore(base, "<base>"), DictStore(finetuned, "<finetuned>"))

    @classmethod
    def from_checkpoints(cls, base: str | os.PathLike[str], finetuned: str | os.PathLike[str]) -> TaskVector:
        """tau between two checkpoint files (any format :func:`open_checkpoint` reads)."""
        from mergekit_dpt.io import open_checkpoint

        return cls.from_stores(open_checkpoint(base), open_checkpoint(finetuned))

    @classmethod
    def from_store(cls, store: TensorStore, info: Mapping[str, Any] | None = None) -> TaskVector:
        """A stored vector (every floating tensor of ``store`` is a component of tau)."""
        keys = floating_keys(store)
        return cls([(1.0, StoredDelta(store))], keys, {k: store.shape(k) for k in keys}, info)

    @classmethod
    def from_source(cls, source: DeltaSource, keys: Sequence[str] | None = None,
                    info: Mapping[str, Any] | None = None) -> TaskVector:
        """The task vector of one :class:`~.deltas.DeltaSource` (over ``keys``, default all of its keys)."""
        keys = list(source.keys() if keys is None else keys)
        return cls([(1.0, source)], keys, {k: source.shape(k) for k in keys}, info)

    @property
    def sources(self) -> tuple[DeltaSource, ...]:
        """The delta sources this vector combines (one for a vector read from one input)."""
        return tuple(term for _, term in self._terms)

    @classmethod
    def from_dict(cls, tensors: Mapping[str, torch.Tensor]) -> TaskVector:
        return cls.from_store(DictStore(tensors, "<task vector>"))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> TaskVector:
        """A task-vector file written by :meth:`save` or ``dptmerge extract``."""
        from mergekit_dpt.io import open_checkpoint
        from mergekit_dpt.provenance import read_provenance

        reader = open_checkpoint(path)
        record = read_provenance(reader.metadata()) or {}
        return cls.from_store(reader, {"file": str(path), **record})

    # mapping-like access ---------------------------------------------------------------------
    def keys(self) -> tuple[str, ...]:
        return self._keys

    def shape(self, key: str) -> tuple[int, ...]:
        return self._shapes[key]

    def __contains__(self, key: object) -> bool:
        return key in self._shapes

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys)

    def __len__(self) -> int:
        return len(self._keys)

    def numel(self) -> int:
        total = 0
        for shape in self._shapes.values():
            n = 1
            for s in shape:
                n *= s
            total += n
        return total

    def __getitem__(self, key: str) -> torch.Tensor:
        """tau[key] as a fresh float32 (or float64) tensor."""
        if key not in self._shapes:
            raise KeyError(key)
        total: torch.Tensor | None = None
        for coef, term in self._terms:
            part = term.value(key)
            if coef != 1.0:
                part = part * coef
            total = part if total is None else _add(total, part)
        if total is None:  # no terms: the zero vector
            return torch.zeros(self._shapes[key])
        return total

    def compute_dtype(self, key: str) -> torch.dtype:
        """float64 if any input of ``key`` is float64, else float32 (reads headers only)."""
        return compute_dtype(*(d for _, term in self._terms for d in term.dtypes(key)))

    def read_into(self, key: str, buffers: Buffers) -> torch.Tensor:
        """tau[key] computed into reusable ``buffers`` (the result is overwritten by the next call)."""
        if len(self._terms) == 1 and self._terms[0][0] == 1.0:
            return self._terms[0][1].read_into(key, buffers)
        return self[key]

    def read_range(self, key: str, start: int, stop: int, base: TensorStore | None = None) -> torch.Tensor | None:
        """Flat entries ``[start, stop)`` of tau[key] read without the rest, or None when this vector
        cannot be read in pieces (a combination of several terms, or an in-memory vector).
        ``base``: the base checkpoint a fine-tune's difference is taken against."""
        if len(self._terms) != 1 or self._terms[0][0] != 1.0:
            return None
        return self._terms[0][1].read_range(key, start, stop, base)  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, torch.Tensor]:
        return {k: self[k] for k in self._keys}

    # arithmetic ------------------------------------------------------------------------------
    def _combine(self, other: TaskVector, sign: float) -> TaskVector:
        if not isinstance(other, TaskVector):
            return NotImplemented
        check_same_keys(self._keys, other._keys, "the left task vector", "the right task vector")
        for key in self._keys:
            check_shape(key, other._shapes[key], self._shapes[key], "the right task vector", "the left task vector")
        terms = list(self._terms) + [(sign * c, t) for c, t in other._terms]
        return TaskVector(terms, self._keys, self._shapes)

    def __add__(self, other: TaskVector) -> TaskVector:
        return self._combine(other, 1.0)

    def __radd__(self, other: object) -> TaskVector:
        if isinstance(other, (int, float)) and other == 0:  # sum([...]) starts from 0
            return self
        return NotImplemented

    def __sub__(self, other: TaskVector) -> TaskVector:
        return self._combine(other, -1.0)

    def __neg__(self) -> TaskVector:
        return self * -1.0

    def __mul__(self, scalar: float) -> TaskVector:
        if isinstance(scalar, bool) or not isinstance(scalar, (int, float)):
            return NotImplemented
        return TaskVector([(float(scalar) * c, t) for c, t in self._terms], self._keys, self._shapes, self.info)

    __rmul__ = __mul__

    def __repr__(self) -> str:
        return f"TaskVector({len(self._keys)} tensors, {self.numel():,} coordinates, {len(self._terms)} term(s))"

    # use -------------------------------------------------------------------------------------
    def apply_to(
        self, base: TensorStore | Mapping[str, torch.Tensor] | str | os.PathLike[str], scale: float = 1.0
    ) -> AppliedModel:
        """The lazy state dict ``base + scale * tau`` (base dtypes kept; non-float keys from base).

        ``base`` is a checkpoint path, an open checkpoint, or an in-memory state dict.
        """
        if isinstance(base, (str, os.PathLike)):
            from mergekit_dpt.io import open_checkpoint

            base = open_checkpoint(base)
        store = base if not isinstance(base, Mapping) else DictStore(base, "<base>")
        missing = sorted(set(self._keys) - set(store.keys()))
        if missing:
            raise KeyMismatchError(
                f"the base {store_label(store)} lacks tensors of the task vector: {format_names(missing)}",
                missing,
            )
        return AppliedModel(store, self, scale)

    def save(self, path: str | os.PathLike[str], metadata: Mapping[str, str] | None = None,
             dtype: torch.dtype = torch.float32, protect: Sequence[str | os.PathLike[str]] = (),
             overwrite: bool = False) -> None:
        """Write tau to a safetensors file, streamed tensor by tensor, atomically (an existing file is
        replaced only if this toolkit wrote it, unless ``overwrite``)."""
        from mergekit_dpt.io import CheckpointWriter, TensorInfo

        specs = [TensorInfo(k, self._shapes[k], dtype) for k in self._keys]
        with CheckpointWriter(path, specs, metadata, protect=protect, overwrite=overwrite) as writer:
            for key in self._keys:
                writer.write(key, self[key].to(dtype))


def _add(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    wide = compute_dtype(a.dtype, b.dtype)
    return a.to(wide) + b.to(wide)


class AppliedModel(Mapping[str, torch.Tensor]):
    """A lazy state dict: ``base[key] + scale * tau[key]`` cast to the base dtype."""

    def __init__(self, base: TensorStore, tau: TaskVector, scale: float) -> None:
        self._base, self._tau, self._scale = base, tau, scale

    def __getitem__(self, key: str) -> torch.Tensor:
        value = self._base.get_tensor(key)
        if key not in self._tau:
            return value
        wide = compute_dtype(value.dtype)
        return (value.to(wide) + self._scale * self._tau[key]).to(value.dtype)

    def __iter__(self) -> Iterator[str]:
        return iter(self._base.keys())

    def __len__(self) -> int:
        return len(self._base.keys())


class VectorDelta:
    """A :class:`~mergekit_dpt.taskvector.TaskVector` given as an input (in memory or lazy)."""

    kind = "vector"
    store = None
    finetuned = None

    def __init__(self, vector: TaskVector, label: str) -> None:
        self.vector = vector
        self.label = label
        self._buffers = Buffers()

    def keys(self) -> Sequence[str]:
        return self.vector.keys()

    def shape(self, key: str) -> tuple[int, ...]:
        return self.vector.shape(key)

    def dtypes(self, key: str) -> tuple[torch.dtype, ...]:
        return (self.vector.compute_dtype(key),)

    def value(self, key: str) -> torch.Tensor:
        return self.vector[key]

    def read_into(self, key: str, buffers: Buffers) -> torch.Tensor:
        return self.vector.read_into(key, buffers)

    def delta_into(self, key: str, out: torch.Tensor, base: torch.Tensor,
                   stored: torch.Tensor | None = None) -> torch.Tensor:
        return out.copy_(self.vector.read_into(key, self._buffers).reshape(-1))

    def read_range(self, key: str, start: int, stop: int, base: TensorStore) -> None:
        return None  # a lazy combination is not read in pieces

    def files(self) -> list[Path]:
        return []

    def close(self) -> None:
        return None
