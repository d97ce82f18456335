"""DPT mask files: which coordinates of each parameter a task owns.

A mask file is a safetensors (or any format ``open_checkpoint`` reads) holding bool or uint8 tensors
named like the parameters they mask (non-zero = in the mask). DPT writes them with provenance
``kind="mask"``. A parameter absent from the file means "no coordinate of this tensor is in the
mask" only when the file says so (``"complete": true`` in its provenance record, or a top-level
``complete`` metadata entry equal to ``"true"``); otherwise an absent parameter is an error, because
a truncated or foreign mask file would silently drop a task from the merge.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch

from mergekit_dpt.checks import check_mask_file
from mergekit_dpt.provenance import read_provenance

MASK_KIND = "mask"


class MaskFile:
    """A lazily read mask file (or an in-memory ``{name: bool tensor}`` mapping)."""

    def __init__(self, store: Any, label: str, complete: bool, files: Iterable[Path] = ()) -> None:
        self.store = store
        self.label = label
        self.complete = complete
        self.files = list(files)

    def check(self, keys: Iterable[str], shapes: Mapping[str, tuple[int, ...]], base_keys: set[str]) -> None:
        """Refuse masks of unknown tensors, wrong dtypes or shapes, and unexplained gaps."""
        check_mask_file(self.store, self.label, keys, shapes, base_keys, self.complete)

    def get(self, key: str, numel: int) -> torch.Tensor:
        """The flat bool mask of ``key`` (all False when the file is complete and lacks it)."""
        if key not in self.store.keys():
            return torch.zeros(numel, dtype=torch.bool)
        values = self.store.get_tensor(key).reshape(-1)
        return values if values.dtype == torch.bool else values != 0


def open_mask(source: str | os.PathLike[str] | Mapping[str, torch.Tensor] | MaskFile) -> MaskFile:
    """A :class:`MaskFile` from a path, an in-memory mapping (complete by definition) or itself."""
    if isinstance(source, MaskFile):
        return source
    if isinstance(source, Mapping):
        from mergekit_dpt.taskvector.stores import DictStore

        return MaskFile(DictStore(source, "<mask>"), "<mask>", complete=True)
    from mergekit_dpt.io import open_checkpoint

    reader = open_checkpoint(source)
    return MaskFile(reader, str(source), is_complete(reader.metadata()), reader.files)


def is_complete(metadata: Mapping[str, str]) -> bool:
    """Whether a mask file's metadata declares absent tensors to be empty masks."""
    record = read_provenance(metadata) or {}
    return record.get("complete") is True or metadata.get("complete", "").lower() == "true"


def mask_metadata(**fields: Any) -> dict[str, str]:
    """Provenance metadata for a mask file (``kind="mask"``, ``complete`` defaults to true)."""
    from mergekit_dpt.provenance import provenance

    return provenance(MASK_KIND, **{"complete": True, **fields})
