"""The opened inputs of a merge (:class:`InputSet`): the base, every task's delta and DPT mask, read
tensor by tensor into reused buffers (fresh allocations page-fault and dominate streaming passes).
:func:`mergekit_dpt.merge.reading.open_inputs` builds one."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from mergekit_dpt.checks import all_finite, check_finite
from mergekit_dpt.merge.masks import MaskFile
from mergekit_dpt.taskvector.deltas import DeltaSource
from mergekit_dpt.taskvector.stores import Buffers, compute_dtype


@dataclass
class TaskInput:
    """One task: its name, where its delta comes from (one :class:`DeltaSource`), and its DPT mask."""

    name: str
    source: DeltaSource
    metadata: Mapping[str, str] = field(default_factory=dict)
    mask: MaskFile | None = None

    @property
    def label(self) -> str:
        return self.source.label

    @property
    def kind(self) -> str:
        """For provenance records only ("finetuned", "stored", "vector", "reference")."""
        return self.source.kind

    @property
    def store(self) -> Any:
        """The checkpoint its tensors are read from key by key (read ahead); None in memory."""
        return self.source.store

    def files(self) -> list[Path]:
        return self.source.files()


@dataclass(frozen=True)
class Fetched:
    """One tensor's stored values, read ahead (see :meth:`InputSet.fetch`)."""

    key: str
    base: torch.Tensor
    tasks: list[torch.Tensor | None]


@dataclass
class InputSet:
    """The opened inputs of a merge and the fate of every base tensor."""

    base: Any  # a Checkpoint or DictStore; for base-less linear merges, the first input
    base_label: str
    tasks: list[TaskInput]
    keys: list[str]  # merged floating tensors (canonical names, sorted)
    copied: dict[str, str]  # base tensor -> why it is copied unchanged
    aliases: dict[str, str]  # tied alias -> canonical name (merged once)
    nonfloat_differs: list[str] = field(default_factory=list)
    buffers: Buffers = field(default_factory=Buffers)
    allow_nonfinite: bool = False  # NaN/Inf input values are merged instead of refused
    left_out: dict[str, list[str]] = field(default_factory=dict)  # --allow-missing: tensor -> inputs holding it

    @property
    def num_tasks(self) -> int:
        return len(self.tasks)

    @property
    def has_masks(self) -> bool:
        return any(t.mask is not None for t in self.tasks)

    def output_keys(self) -> list[str]:
        return list(self.base.keys())

    def shape(self, key: str) -> tuple[int, ...]:
        return tuple(self.base.shape(key))

    def numel(self, key: str) -> int:
        n = 1
        for s in self.shape(key):
            n *= s
        return n

    def compute_dtype(self, key: str) -> torch.dtype:
        return compute_dtype(self.base.dtype(key), *(d for t in self.tasks for d in t.source.dtypes(key)))

    def base_nbytes(self, key: str) -> int:
        return self.numel(key) * self.base.dtype(key).itemsize

    def task_nbytes(self, task: int, key: str) -> int:
        t = self.tasks[task]
        return 0 if t.store is None else self.numel(key) * t.store.dtype(key).itemsize

    def buffer(self, name: str, key: str, dtype: torch.dtype | None = None) -> torch.Tensor:
        """A reused flat buffer sized for ``key`` (compute dtype unless given)."""
        return self.buffers.get(name, self.numel(key), dtype or self.compute_dtype(key))

    def read_base(self, key: str, raw: Fetched | None = None) -> torch.Tensor:
        """The base values of ``key``, flat, in the compute dtype (a reused buffer)."""
        cdtype = self.compute_dtype(key)
        if raw is not None:  # whole, or a piece (sized by what was fetched)
            if raw.base.dtype == cdtype:
                return raw.base
            return self.buffers.get("base", raw.base.numel(), cdtype).copy_(raw.base)
        return _read_as(self.base, key, self.buffer("base", key), self.buffers, cdtype)

    def read_delta(self, task: int, key: str, base: torch.Tensor, out: torch.Tensor,
                   raw: Fetched | None = None) -> torch.Tensor:
        """Task ``task``'s delta of ``key`` into ``out`` (or into its prefetched buffer); NaN/Inf refused."""
        t = self.tasks[task]
        out = t.source.delta_into(key, out, base, raw.tasks[task] if raw is not None else None)
        if not self.allow_nonfinite and not all_finite(out):
            check_finite(key, out, t.label, culprit=None if all_finite(base) else self.base_label)
        return out

    def sample_delta(self, task: int, key: str, ranges: Sequence[tuple[int, int]]) -> torch.Tensor | None:
        """Task ``task``'s delta at the flat ``ranges`` of ``key`` (compute dtype), read without the rest.

        None when the task cannot be read in pieces (an in-memory task vector).
        """
        parts = []
        for start, stop in ranges:
            values = self.tasks[task].source.read_range(key, start, stop, self.base)
            if values is None:
                return None
            parts.append(values.to(self.compute_dtype(key)))
        return torch.cat(parts) if parts else torch.empty(0, dtype=self.compute_dtype(key))

    def can_prefetch(self) -> bool:
        """Whether every input is a file read by positional I/O (worth reading ahead in a thread)."""
        stores = [self.base, *(t.store for t in self.tasks if t.store is not None)]
        return all(s.files for s in stores) and all(t.kind != "vector" for t in self.tasks)

    def can_split(self) -> bool:
        """Whether every input of a tensor can be read in pieces into reused buffers (files opened
        with :func:`mergekit_dpt.io.open_checkpoint`; masks from files or memory)."""
        from mergekit_dpt.io.reader import Checkpoint

        if not isinstance(self.base, Checkpoint):
            return False
        for t in self.tasks:
            if t.kind == "reference" and t.store is None:
                continue
            if t.kind not in ("finetuned", "stored") or not isinstance(t.store, Checkpoint):
                return False
            if t.mask is not None and not hasattr(t.mask.store, "read_range"):
                return False
        return True

    def fetch_range(self, key: str, slot: str, start: int, stop: int) -> Fetched:
        """Entries ``[start, stop)`` of ``key``'s stored base and task tensors into the buffers of
        ``slot`` (positional reads; needs :meth:`can_split`)."""
        n = stop - start
        names = [f"pre{slot}.base"] + [f"pre{slot}.{i}" for i in range(self.num_tasks)]
        base = self.base.read_range(key, start, stop, out=self.buffers.get(names[0], n, self.base.dtype(key)))
        tasks: list[torch.Tensor | None] = []
        for i, t in enumerate(self.tasks):
            if t.store is not None:
                buf = self.buffers.get(names[i + 1], n, t.store.dtype(key))
                tasks.append(t.store.read_range(key, start, stop, out=buf))
            else:
                tasks.append(None)
        return Fetched(key, base, tasks)

    def fetch(self, key: str, slot: str) -> Fetched:
        """Read ``key``'s stored base and task tensors into the buffers of ``slot`` (I/O only).

        Slot ``"big"`` reads into the buffers that :meth:`read_base` and the deltas use (the
        statistics passes have already touched them: no second set of the largest tensor's size).
        Buffers are keyed by (name, dtype), and a delta source writes into its ``out`` buffer only
        when the stored dtype differs from the compute dtype, so a read into ``"big"`` never
        overwrites what the tensor being computed uses.
        """
        n = self.numel(key)
        names = (["base"] + [f"delta{i}" for i in range(self.num_tasks)] if slot == "big" else
                 [f"pre{slot}.base"] + [f"pre{slot}.{i}" for i in range(self.num_tasks)])
        base = self.base.get_tensor(key, out=self.buffers.get(names[0], n, self.base.dtype(key)))
        tasks: list[torch.Tensor | None] = []
        for i, t in enumerate(self.tasks):
            if t.store is not None:
                buf = self.buffers.get(names[i + 1], n, t.store.dtype(key))
                tasks.append(t.store.get_tensor(key, out=buf).reshape(-1))
            else:
                tasks.append(None)
        return Fetched(key, base.reshape(-1), tasks)

    def read_mask(self, task: int, key: str, span: tuple[int, int] | None = None) -> torch.Tensor | None:
        """Task ``task``'s DPT mask of ``key``, flat bool (entries ``span`` only, if given)."""
        mask = self.tasks[task].mask
        if mask is None:
            return None
        if span is None:
            return mask.get(key, self.numel(key))
        if key not in mask.store.keys():  # as MaskFile.get: absent from a complete file = empty
            return torch.zeros(span[1] - span[0], dtype=torch.bool)
        values = mask.store.read_range(key, *span).reshape(-1)
        return values if values.dtype == torch.bool else values != 0

    def read_copy(self, key: str, buffer: str = "copy") -> torch.Tensor:
        """A copied tensor's base value (the reused buffer ``buffer`` of its own dtype)."""
        dtype = self.base.dtype(key)
        flat = self.buffers.get(buffer, self.numel(key), dtype)
        return self.base.get_tensor(key, out=flat).reshape(-1)

    def close(self) -> None:
        """Close every file the inputs hold open (base, task checkpoints, mask files). Safe to call twice."""
        self.base.close()
        for t in self.tasks:
            t.source.close()
            if t.mask is not None:
                t.mask.store.close()

    def files(self) -> list[Path]:
        paths = list(self.base.files)
        for t in self.tasks:
            paths += t.files()
            if t.mask is not None:
                paths += t.mask.files
        return paths


def _read_as(store: Any, key: str, out: torch.Tensor, buffers: Buffers, dtype: torch.dtype) -> torch.Tensor:
    stored = store.dtype(key)
    if stored == dtype:
        return store.get_tensor(key, out=out).reshape(-1)
    stage = buffers.get("stage", out.numel(), stored)
    out.copy_(store.get_tensor(key, out=stage).reshape(-1))
    return out
