"""What a merge method sees of one parameter tensor: :class:`TensorContext` and :class:`TaskTensor`.

A method is a function ``combine(ctx, params) -> merged task vector`` over ONE tensor. The engine
fills the context with the base values, every task's delta (already restricted to its DPT mask and
passed through the method's ``prepare`` step), the weights, and whatever whole-model statistic the
method asked for (a global top-K selection, a model-wide sum). The method never reads files.

Tensors are flat (1-D) and in the compute dtype (float32; float64 stays float64). Elementwise work
goes chunk by chunk (:meth:`TensorContext.chunks`), so temporaries stay small whatever the size of
the tensor; the chunk size is fixed, so random draws made chunk by chunk are reproducible.

Ownership: ``ctx.deltas`` and ``ctx.out`` are scratch buffers lent for this call (the engine reads
the next tensor into them afterwards): a method may overwrite them and may return one of them. It
must compute :meth:`keep` masks of a chunk before overwriting that chunk of a delta.
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.select import Selection, TieRule
from mergekit_dpt.select.keys import magnitude_keys
from mergekit_dpt.taskvector.stores import Buffers

CHUNK = 1 << 18  # elements per chunk; fixed, because random draws are made chunk by chunk


def chunk_slices(numel: int) -> list[slice]:
    """The flat slices ``[0, CHUNK), [CHUNK, 2 CHUNK), ...`` covering ``numel`` elements."""
    return [slice(start, min(start + CHUNK, numel)) for start in range(0, numel, CHUNK)]


def chunk_name(task: int, key: str, chunk: int) -> str:
    """The name under which chunk ``chunk`` of task ``task``'s tensor ``key`` enters a selection."""
    return f"{task}/{chunk}/{key}"


def seed_for(seed: int, key: str, task: int, salt: str = "") -> int:
    """A 63-bit generator seed derived from (seed, tensor name, task index, salt).

    Skipping or reordering tensors changes no other tensor's draws.
    """
    digest = hashlib.blake2b(f"{seed}\x00{key}\x00{task}\x00{salt}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & 0x7FFF_FFFF_FFFF_FFFF


def exclude_ineligible(keys: torch.Tensor, eligible: torch.Tensor | None) -> torch.Tensor:
    """Keys of coordinates outside ``eligible`` set to -1 (they never enter a top-K), in place."""
    if eligible is not None:
        keys.masked_fill_(~eligible.reshape(-1), -1)
    return keys


def selection_mask(
    selection: Selection, task: int, key: str, chunk: int, values: torch.Tensor, eligible: torch.Tensor | None,
    scratch: Buffers | None = None,
) -> torch.Tensor:
    """The bool keep-mask of one chunk of a task's tensor under ``selection``.

    Equal to ``selection.mask_keys(chunk_name(...), keys)``; with ``scratch`` the keys and the mask
    live in reused buffers (the mask is then valid until the next call with the same scratch).
    """
    n = values.numel()
    if selection.threshold_key is None:
        if eligible is not None and selection.keep_all:
            return eligible.reshape(-1).clone()
        return torch.full((n,), selection.keep_all, dtype=torch.bool)
    pool = scratch if scratch is not None else Buffers()
    keys = magnitude_keys(values, selection.key_dtype, out=pool.get("mask_keys", n, selection.key_dtype))
    exclude_ineligible(keys, eligible)
    if selection.rule is TieRule.EXACT_COUNT and selection.tie_quota.get(chunk_name(task, key, chunk)):
        return selection.mask_keys(chunk_name(task, key, chunk), keys)
    out = pool.get(f"mask{task}", n, torch.bool)
    compare = torch.gt if selection.rule in (TieRule.STRICT_GT, TieRule.EXACT_COUNT) else torch.ge
    return compare(keys, selection.threshold_key, out=out)


_INCLUSIVE = (TieRule.EXACT_GE, TieRule.TIES_REFERENCE)


def shrink_to_selection(selection: Selection, task: int, key: str, chunk: int, values: torch.Tensor) -> None:
    """Zero, in place, the entries of a chunk that ``selection`` does not keep.

    The fast path of ``values *= selection_mask(...)`` (one float operation instead of bool masks);
    coordinates outside a DPT mask must already be 0. Bit-identical to masking.
    """
    from mergekit_dpt.merge.steps import shrink

    if selection.threshold_key is None or selection.threshold is None:
        if not selection.keep_all:
            values.zero_()
        return
    if selection.key_dtype == torch.int64 and values.dtype != torch.float64:  # mixed-precision scope
        values.mul_(selection_mask(selection, task, key, chunk, values, None))
        return
    quota = selection.tie_quota.get(chunk_name(task, key, chunk), 0) if selection.rule is TieRule.EXACT_COUNT else 0
    if quota:
        ties = torch.nonzero(values.abs() == selection.threshold).reshape(-1)[:quota]
        saved = values[ties]
    shrink(values, selection.threshold, inclusive=selection.rule in _INCLUSIVE, out=values)
    if quota:
        values[ties] = saved


def keeps_zeros(selection: Selection) -> bool:
    """Whether the selection may keep entries equal to 0 (then counts need exact masks)."""
    if selection.threshold_key is None:
        return selection.keep_all
    return selection.threshold == 0 and selection.rule is not TieRule.STRICT_GT


@dataclass
class TaskTensor:
    """One task's tensor, as seen by a method's per-task ``prepare`` step."""

    name: str
    task: int
    shape: tuple[int, ...]
    seed: int
    eligible: torch.Tensor | None = None  # flat bool DPT mask, or None (every coordinate)

    @property
    def numel(self) -> int:
        n = 1
        for s in self.shape:
            n *= s
        return n

    def chunks(self) -> list[slice]:
        return chunk_slices(self.numel)

    def generator(self, salt: str = "") -> torch.Generator:
        """A fresh generator for this (tensor, task); the same every time it is asked for."""
        return torch.Generator().manual_seed(seed_for(self.seed, self.name, self.task, salt))


@dataclass
class TensorContext:
    """Everything a method's ``combine`` step may use for one tensor (see the module docstring)."""

    name: str
    shape: tuple[int, ...]
    base: torch.Tensor  # flat, compute dtype (borrowed; do not modify)
    deltas: list[torch.Tensor]  # flat, compute dtype, one per task (scratch: may be overwritten)
    weights: tuple[float, ...]
    seed: int = 0
    eligible: Sequence[torch.Tensor | None] = ()
    selections: Mapping[str, Sequence[Selection]] = field(default_factory=dict)
    statistics: Mapping[str, float] = field(default_factory=dict)
    scratch: Buffers = field(default_factory=Buffers)  # chunk-sized buffers reused across tensors
    out_buffer: Callable[[], torch.Tensor] | None = None  # gives the engine's reused result buffer

    @property
    def out(self) -> torch.Tensor:
        """A flat buffer of the compute dtype, free for the result (allocated on first use)."""
        if self.out_buffer is not None:
            return self.out_buffer()
        if "_out" not in self.__dict__:
            self.__dict__["_out"] = torch.empty(self.numel, dtype=self.base.dtype)
        out: torch.Tensor = self.__dict__["_out"]
        return out

    @property
    def num_tasks(self) -> int:
        return len(self.deltas)

    @property
    def numel(self) -> int:
        return self.base.numel()

    def chunks(self) -> list[slice]:
        return self._chunks

    @functools.cached_property
    def _chunks(self) -> list[slice]:
        return chunk_slices(self.numel)

    def eligible_chunk(self, task: int, sl: slice) -> torch.Tensor | None:
        mask = self.eligible[task] if self.eligible else None
        return None if mask is None else mask[sl]

    def keep(self, label: str, task: int, chunk: int) -> torch.Tensor:
        """The top-K keep-mask (flat bool) of ``chunk`` of task ``task`` under statistic ``label``.

        The mask lives in a reused buffer: it is valid until ``keep`` is asked for the same task again.
        """
        selection = self._selection(label, task)
        sl = self.chunks()[chunk]
        return selection_mask(selection, task, self.name, chunk, self.deltas[task][sl],
                              self.eligible_chunk(task, sl), self.scratch)

    def trim_(self, label: str, task: int, chunk: int) -> torch.Tensor:
        """Zero, in place, the entries of ``chunk`` of ``deltas[task]`` outside its top-K selection."""
        sl = self.chunks()[chunk]
        values = self.deltas[task][sl]
        shrink_to_selection(self._selection(label, task), task, self.name, chunk, values)
        return values

    def exact_masks_needed(self, label: str) -> bool:
        """True when some task's selection may keep zeros (then count claims with :meth:`keep`)."""
        return any(keeps_zeros(self._selection(label, t)) for t in range(self.num_tasks))

    def _selection(self, label: str, task: int) -> Selection:
        try:
            return self.selections[label][task]
        except KeyError:
            raise ParameterError(f"the engine computed no top-K statistic {label!r} for {self.name!r}") from None

    def statistic(self, label: str) -> float:
        """A whole-model scalar the method asked for (e.g. the TIES majority sign sum)."""
        try:
            return self.statistics[label]
        except KeyError:
            raise ParameterError(f"the engine computed no model statistic {label!r}") from None

    def generator(self, task: int, salt: str = "") -> torch.Generator:
        return torch.Generator().manual_seed(seed_for(self.seed, self.name, task, salt))

    def task_tensor(self, task: int) -> TaskTensor:
        mask = self.eligible[task] if self.eligible else None
        return TaskTensor(self.name, task, self.shape, self.seed, mask)
