"""A full model written as ``BASE+ADAPTER``: a PEFT adapter applied to the model it was trained on.

mergekit recipes name such a model ``model: BASE_PATH+ADAPTER_PATH``. Two views of it:

* :func:`adapted_delta` -- its delta against a merge base, as a :class:`~.deltas.DeltaSource`:
  the adapter's own deltas when its base *is* the merge base (same file, or same content
  fingerprint), else ``(adapter base - merge base) + adapter delta``, formed tensor by tensor;
* :func:`open_adapted` -- its full weights (checkpoint protocol): ``adapter base + adapter delta``,
  summed in float32 (float64 stays float64) and rounded once to each weight's stored dtype, for
  places that need a model rather than a delta (a recipe's ``base_model``, slices, base-less merges).

``load_inputs`` accepts :class:`AdaptedModel` items as inputs and as ``base``.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from mergekit_dpt.buffers import Buffers
from mergekit_dpt.errors import CheckpointError
from mergekit_dpt.taskvector.deltas import FinetunedDelta, StoredDelta
from mergekit_dpt.taskvector.stores import TensorStore

if TYPE_CHECKING:
    from mergekit_dpt.adapters import LoraStore
    from mergekit_dpt.io import TensorInfo
    from mergekit_dpt.taskvector.deltas import DeltaSource

PathLike = str | os.PathLike[str]


@dataclass(frozen=True)
class AdaptedModel:
    """The model ``base + adapter``: ``base`` a checkpoint path, ``adapter`` a PEFT adapter path."""

    base: str
    adapter: str

    @property
    def label(self) -> str:
        return f"{self.base}+{self.adapter}"


def split_adapted(value: str) -> AdaptedModel | None:
    """``"BASE+ADAPTER"`` -> AdaptedModel; None when ``value`` is a plain path (an existing path that
    contains ``+`` stays a path). CheckpointError when the right side is not a PEFT adapter."""
    from mergekit_dpt.adapters import is_adapter

    if "+" not in value or os.path.exists(value):
        return None
    base, _, adapter = value.rpartition("+")
    if not base or not adapter:
        raise CheckpointError(f"{value!r}: write a model with an adapter as BASE+ADAPTER (two paths)")
    if not is_adapter(adapter):
        raise CheckpointError(f"{value!r}: {adapter} is not a PEFT adapter (a folder with adapter_config.json and "
                              f"adapter_model.safetensors); BASE+ADAPTER needs one after the '+'")
    return AdaptedModel(base, adapter)


def same_model(a: Any, b: Any) -> bool:
    """Whether two opened checkpoints hold the same weights: one object, the same files, or equal
    content fingerprints (in-memory stores have none and match only themselves)."""
    if a is b:
        return True
    files_a, files_b = [Path(f).resolve() for f in a.files], [Path(f).resolve() for f in b.files]
    if files_a and files_a == files_b:
        return True
    fa, fb = a.fingerprint(), b.fingerprint()
    return fa is not None and fa == fb


def adapted_delta(merge_base: Any, model: AdaptedModel, label: str | None = None) -> DeltaSource:
    """The delta of ``model`` against the opened ``merge_base``; the source owns what it opens
    (``close()`` releases the adapter and, if opened, the adapter's base; never ``merge_base``)."""
    from mergekit_dpt.adapters import open_adapter
    from mergekit_dpt.io import open_checkpoint

    label = label or model.label
    own_base = open_checkpoint(model.base)
    try:
        if same_model(own_base, merge_base):
            own_base.close()
            return StoredDelta(open_adapter(model.adapter, merge_base), label)
        return AdaptedDelta(own_base, open_adapter(model.adapter, own_base), merge_base, label)
    except BaseException:
        own_base.close()
        raise


class AdaptedDelta(FinetunedDelta):
    """(adapter base - merge base) + adapter delta: a fine-tune of the merge base whose weights are an
    adapter on another checkpoint of the same architecture. ``store`` is the adapter's base (the engine
    reads it ahead); the adapter's factors are small and read when the delta is formed."""

    kind = "adapted"

    def __init__(self, own_base: Any, adapter: LoraStore, merge_base: Any, label: str) -> None:
        super().__init__(own_base, merge_base, label)
        self._adapter = adapter

    @property
    def finetuned(self) -> Any:
        return None  # the full weights are not one checkpoint (see open_adapted)

    def keys(self) -> list[str]:
        return [k for k in super().keys() if k in self._adapter]

    def value(self, key: str) -> torch.Tensor:
        delta = super().value(key)
        return delta.add_(self._adapter.get_tensor(key).to(delta.dtype))

    def read_into(self, key: str, buffers: Buffers) -> torch.Tensor:
        delta = super().read_into(key, buffers)
        if delta.dtype != torch.float32:
            return delta.add_(self._adapter.get_tensor(key).to(delta.dtype))
        return delta.add_(self._adapter.get_tensor(key, out=buffers.get("lora", delta.numel(), torch.float32)))

    def delta_into(self, key: str, out: torch.Tensor, base: torch.Tensor,
                   stored: torch.Tensor | None = None) -> torch.Tensor:
        delta = super().delta_into(key, out, base, stored)
        lora = self._adapter.get_tensor(key, out=self._buffers.get("lora", delta.numel(), torch.float32))
        return delta.add_(lora.reshape(-1).to(delta.dtype))

    def read_range(self, key: str, start: int, stop: int, base: TensorStore) -> torch.Tensor:
        delta = super().read_range(key, start, stop, base)
        return delta.add_(self._adapter.read_range(key, start, stop).to(delta.dtype))

    def files(self) -> list[Path]:
        return [*super().files(), *self._adapter.files]

    def close(self) -> None:
        self._adapter.close()
        super().close()


def open_adapted(model: AdaptedModel) -> AdaptedStore:
    """The full weights of ``model`` (checkpoint protocol), formed one tensor at a time."""
    from mergekit_dpt.adapters import open_adapter
    from mergekit_dpt.io import open_checkpoint

    base = open_checkpoint(model.base)
    try:
        return AdaptedStore(model, base, open_adapter(model.adapter, base))
    except BaseException:
        base.close()
        raise


class AdaptedStore:
    """``base + adapter delta`` in the base's dtypes (summed in float32, rounded once to the stored
    dtype); tensors the adapter leaves alone, and non-floating ones, are the base's own."""

    format = "adapted"

    def __init__(self, model: AdaptedModel, base: Any, adapter: LoraStore) -> None:
        self.model = model
        self.path = model.label
        self.files: list[Path] = [*base.files, *adapter.files]
        self.aliases: dict[str, str] = dict(base.aliases)
        self._base, self._adapter = base, adapter
        self._adapted = set(adapter.adapted_keys)
        self._buffers = Buffers()

    def __enter__(self) -> AdaptedStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<AdaptedStore {self.path!r}>"

    def close(self) -> None:
        self._adapter.close()
        self._base.close()

    def keys(self) -> list[str]:
        return list(self._base.keys())

    def __contains__(self, key: object) -> bool:
        return key in self._base

    def __len__(self) -> int:
        return len(self._base)

    def __iter__(self) -> Iterator[str]:
        return iter(self.keys())

    def info(self, key: str) -> TensorInfo:
        return self._base.info(key)

    def shape(self, key: str) -> tuple[int, ...]:
        return tuple(self._base.shape(key))

    def dtype(self, key: str) -> torch.dtype:
        return self._base.dtype(key)

    def get_tensor(self, key: str, out: torch.Tensor | None = None) -> torch.Tensor:
        weight: torch.Tensor = self._base.get_tensor(key, out=out)
        if key not in self._adapted:
            return weight
        delta = self._adapter.get_tensor(key, out=self._buffers.get("delta", weight.numel(), torch.float32))
        if weight.dtype in (torch.float32, torch.float64):
            return weight.add_(delta.to(weight.dtype))
        return weight.copy_(weight.to(torch.float32).add_(delta))

    def read_range(self, key: str, start: int, stop: int) -> torch.Tensor:
        weight: torch.Tensor = self._base.read_range(key, start, stop)
        if key not in self._adapted:
            return weight
        delta = self._adapter.read_range(key, start, stop)
        if weight.dtype in (torch.float32, torch.float64):
            return weight.add_(delta.to(weight.dtype))
        return weight.to(torch.float32).add_(delta).to(weight.dtype)

    def metadata(self) -> dict[str, str]:
        from mergekit_dpt.adapters import ADAPTER_METADATA_KEY

        meta: dict[str, str] = dict(self._base.metadata())
        meta[ADAPTER_METADATA_KEY] = self._adapter.metadata()[ADAPTER_METADATA_KEY]
        return meta

    def num_params(self) -> int:
        return int(self._base.num_params())

    def header_sha256(self) -> str | None:
        return _pair(self._base.header_sha256(), self._adapter.header_sha256())

    def fingerprint(self) -> str | None:
        return _pair(self._base.fingerprint(), self._adapter.fingerprint())


def _pair(first: str | None, second: str | None) -> str | None:
    if first is None or second is None:
        return None
    return hashlib.sha256(f"{first}+{second}".encode()).hexdigest()


__all__ = ["AdaptedDelta", "AdaptedModel", "AdaptedStore", "adapted_delta", "open_adapted", "same_model",
           "split_adapted"]
