"""Where task vectors read from: checkpoint readers or in-memory dicts, and key/shape checks."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import torch

from mergekit_dpt.buffers import Buffers
from mergekit_dpt.checks import check_keys as check_same_keys
from mergekit_dpt.errors import KeyMismatchError, ParameterError

if TYPE_CHECKING:
    from mergekit_dpt.io import TensorInfo

__all__ = ["Buffers", "DictStore", "TensorStore", "check_same_keys", "compute_dtype", "floating_keys", "store_label"]


class TensorStore(Protocol):
    """What a task vector reads from: a checkpoint reader or an in-memory dict wrapper."""

    @property
    def path(self) -> object: ...  # the file, or a label such as "<base>", for messages

    def keys(self) -> list[str]: ...

    def shape(self, key: str) -> tuple[int, ...]: ...

    def dtype(self, key: str) -> torch.dtype: ...

    def get_tensor(self, key: str, out: torch.Tensor | None = None) -> torch.Tensor: ...


class DictStore:
    """The checkpoint protocol of :class:`mergekit_dpt.io.Checkpoint` over an in-memory mapping.

    The mapping is copied (never modified); ``get_tensor`` returns fresh tensors. In-memory tensors
    have no file identity: ``files`` is empty, and ``header_sha256()`` and ``fingerprint()`` return None.
    """

    format = "memory"

    def __init__(
        self, tensors: Mapping[str, torch.Tensor], label: str = "<memory>", metadata: Mapping[str, str] | None = None
    ) -> None:
        self._tensors = {k: tensors[k] for k in sorted(tensors)}
        self._metadata = dict(metadata or {})
        self.path = label
        self.files: list[Path] = []
        self.aliases: dict[str, str] = {}

    def __enter__(self) -> DictStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<DictStore {self.path!r} {len(self)} tensors>"

    def close(self) -> None:
        """Nothing to release (kept for the checkpoint protocol)."""

    def keys(self) -> list[str]:
        return list(self._tensors)

    def __contains__(self, key: object) -> bool:
        return key in self._tensors

    def __len__(self) -> int:
        return len(self._tensors)

    def __iter__(self) -> Iterator[str]:
        return iter(self._tensors)

    def info(self, key: str) -> TensorInfo:
        from mergekit_dpt.io import TensorInfo

        t = self._tensor(key)
        return TensorInfo(key, tuple(t.shape), t.dtype)

    def shape(self, key: str) -> tuple[int, ...]:
        return tuple(self._tensor(key).shape)

    def dtype(self, key: str) -> torch.dtype:
        return self._tensor(key).dtype

    def get_tensor(self, key: str, out: torch.Tensor | None = None) -> torch.Tensor:
        t = self._tensor(key).detach()
        if out is None:
            return t.clone()
        view = out[: t.numel()].view(t.shape)
        view.copy_(t)
        return view

    def read_range(self, key: str, start: int, stop: int) -> torch.Tensor:
        """Elements ``[start, stop)`` of the flattened tensor ``key`` (a fresh 1-D tensor)."""
        t = self._tensor(key).detach().reshape(-1)
        if not 0 <= start <= stop <= t.numel():
            raise ParameterError(f"{self.path}: range [{start}, {stop}) is outside tensor {key!r} of {t.numel()}")
        return t[start:stop].clone()

    def metadata(self) -> dict[str, str]:
        return dict(self._metadata)

    def num_params(self) -> int:
        return sum(t.numel() for t in self._tensors.values())

    def header_sha256(self) -> str | None:
        return None

    def fingerprint(self) -> str | None:
        return None

    def _tensor(self, key: str) -> torch.Tensor:
        try:
            return self._tensors[key]
        except KeyError:
            raise KeyMismatchError(f"{self.path} has no tensor named {key!r}", missing=[key]) from None


def store_label(store: TensorStore) -> str:
    """The file (or in-memory label) a store reads from, for messages."""
    return str(store.path)


def compute_dtype(*dtypes: torch.dtype) -> torch.dtype:
    """float64 if any input is float64, else float32."""
    return torch.float64 if torch.float64 in dtypes else torch.float32


def floating_keys(store: TensorStore) -> list[str]:
    return [k for k in store.keys() if store.dtype(k).is_floating_point]
