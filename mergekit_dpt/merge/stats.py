"""Whole-model statistics a method asks for, computed by the engine in streaming passes.

A method's ``stats(params, num_tasks)`` returns one :class:`Request`:

* ``top_k``: one top-K% selection per task over the task's prepared, masked delta, either over
  the whole model (``scope="global"``: exact, through :func:`mergekit_dpt.select.select_scoped`, two
  streaming passes for float32 whatever the number of tasks) or per tensor (computed in memory
  while merging). The engine then trims every delta to its selection before ``combine`` (``trim``)
  and, if asked (``masks``), hands ``combine`` the keep-masks;
* ``majority_sign``: the TIES global majority sign, sign(sum over coordinates of
  sign(sum_t w_t trimmed tau_t)); one extra pass, run after the selections are known.

Top-K counts are ``floor(d * K / 100)`` of the scope's d coordinates, in exact decimal arithmetic.
A DPT mask restricts which coordinates may be selected; K still counts from the whole scope (the
k kept are the largest of the mask), capped at the mask's size.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import torch

from mergekit_dpt.devices import CPU, DeviceBuffers, is_cpu
from mergekit_dpt.merge.context import TaskTensor
from mergekit_dpt.merge.selection import chunk_name, chunk_slices
from mergekit_dpt.select import (
    MappingSource,
    Selection,
    TieRule,
    bracket_selection,
    keep_count,
    scope_sizes,
    select_scoped,
)
from mergekit_dpt.taskvector.stores import Buffers

if TYPE_CHECKING:
    from mergekit_dpt.merge.reading import InputSet

Progress = Callable[[int, int], None]  # (bytes read, task tensors read) since the last call
MAJORITY = "majority"  # the name of the majority-sign sum in the output metadata


@dataclass(frozen=True)
class TopK:
    """Per-task top-K% selections (``percent`` per task) under tie rule ``rule``."""

    percent: tuple[float, ...]
    rule: TieRule
    scope: str = "global"  # "global" (over the whole model) | "tensor" (each tensor on its own)
    min_keep: int = 0  # per-tensor scope: keep at least this many per tensor (mergekit keeps 1)
    label: str = "trim"  # the selection's name in the output metadata

    def __post_init__(self) -> None:
        if self.scope not in ("global", "tensor"):
            raise ValueError(f"TopK scope must be 'global' or 'tensor', got {self.scope!r}")


@dataclass(frozen=True)
class Request:
    """What a method asks the engine to compute before ``combine`` (see the module docstring)."""

    top_k: TopK | None = None
    trim: bool = True  # zero each delta outside its top-K selection before combine
    masks: bool = False  # pass the keep-masks (or, without top_k, the DPT masks) as stats.masks
    majority_sign: bool = False


NO_REQUEST = Request()


@dataclass
class Statistics:
    """What the engine computed: global selections (label -> one per task) and model sums.

    ``tensor_selections`` caches per-tensor selections (tensor -> one per task) computed during the
    sums pass, so the merge pass does not compute them again.
    """

    selections: dict[str, list[Selection]]
    sums: dict[str, float]
    tensor_selections: dict[str, list[Selection]] = field(default_factory=dict)
    folded: Any = None  # a topfold.TopKFold: ``selections`` are provisional until the merge pass resolves them

    def summary(self) -> dict[str, Any]:
        """Thresholds and counts per selection, for the output metadata."""
        out: dict[str, Any] = {}
        for label, per_task in self.selections.items():
            out[label] = [{"k": s.k, "kept": s.kept, "n": s.n, "threshold": s.threshold} for s in per_task]
        return {"selections": out, "sums": dict(self.sums)} if out or self.sums else {}

    def majority_sign(self) -> float:
        total = self.sums.get(MAJORITY, 0.0)
        return 1.0 if total > 0 else (-1.0 if total < 0 else 0.0)


def keep_all(rule: TieRule, n: int) -> Selection:
    """A selection keeping every coordinate (K = 100 under a rule that keeps ties)."""
    return Selection(rule, n, n, n, None, None, True, torch.int32, {})


def task_count(n_scope: int, percent: float, n_eligible: int, min_keep: int = 0) -> int:
    """The count a task keeps: K% of the scope (at least ``min_keep``), at most its eligible coordinates."""
    k = max(keep_count(n_scope, percent), min(min_keep, n_scope))
    return min(k, n_eligible)


def keeps_everything(request: TopK, task: int) -> bool:
    """Whether ``task``'s K = 100 under a rule that keeps ties (no threshold needed)."""
    return request.percent[task] == 100 and request.rule is not TieRule.STRICT_GT


def tensor_selections(
    request: TopK, key: str, deltas: Sequence[torch.Tensor], eligible: Sequence[torch.Tensor | None]
) -> list[Selection]:
    """The per-tensor selections of ``request`` for one tensor (one per task, chunk-named)."""
    numel = deltas[0].numel() if deltas else 0
    slices = chunk_slices(numel)
    tensors: dict[str, torch.Tensor] = {}
    masks: dict[str, torch.Tensor] = {}
    scope_of: dict[str, int] = {}
    names: list[list[str]] = []
    for t, delta in enumerate(deltas):
        names.append([chunk_name(t, key, c) for c in range(len(slices))])
        for name, sl in zip(names[t], slices):
            tensors[name] = delta[sl]
            scope_of[name] = t
            if eligible[t] is not None:
                masks[name] = eligible[t][sl]  # type: ignore[index]
    elig = masks if masks else None
    source = MappingSource(tensors)
    sizes = scope_sizes(source, scope_of, elig)

    def fast(rule: TieRule, t: int, k: int) -> Selection | None:
        return bracket_selection(rule, deltas[t], k, sizes.get(t, 0), slices, names[t])

    return _select(request, len(deltas), numel, sizes, source, scope_of, elig, fast)


def _select(
    request: TopK,
    num_tasks: int,
    n_scope: int,
    sizes: Mapping[int, int],
    source: Any,
    scope_of: Mapping[str, int],
    eligible: Any,
    fast: Callable[[TieRule, int, int], Selection | None] | None = None,
    sampler: Callable[[str, int], torch.Tensor | None] | None = None,
) -> list[Selection]:
    """One selection per task (scope id of task t is t): ``fast`` first, else one select_scoped call."""
    rule = request.rule
    out = [keep_all(rule, sizes.get(t, 0)) for t in range(num_tasks)]
    wanted: list[tuple[int, int]] = []
    for t in range(num_tasks):
        if keeps_everything(request, t) and eligible is None:
            continue
        k = task_count(n_scope, request.percent[t], sizes.get(t, 0), request.min_keep)
        quick = fast(rule, t, k) if fast is not None else None
        if quick is not None:
            out[t] = quick
        else:
            wanted.append((t, k))
    if wanted:
        for (t, _), selection in zip(wanted, select_scoped(source, wanted, rule, scope_of, eligible, sampler)):
            out[t] = selection
    return out


SAMPLE_BLOCK = 256  # contiguous elements per sampled block


class TaskChunkSource:
    """A TensorSource over every task's prepared, masked delta, tensor by tensor, in chunks.

    Names are ``chunk_name(task, key, chunk)`` in the order key, task, chunk, so the base of a tensor
    is read once per pass and one task's delta is held at a time. A tensor larger than the window (the
    merge pass's piece, when the inputs can be read in pieces) is read in windows: its names go window
    by window (key, window, task, chunk), so the base of a window is read once per pass too; every
    scope (task) still sees its chunks in position order, which is all a selection depends on.
    """

    def __init__(self, inputs: InputSet, prepare: Any, params: Any, seed: int, progress: Progress | None,
                 device: torch.device = CPU) -> None:
        self._inputs = inputs
        self._device = DeviceBuffers(device)  # values and masks are uploaded there (nothing on the CPU)
        self._prepare = prepare
        self._params = params
        self._seed = seed
        self._progress = progress
        self._index: dict[str, tuple[int, str, slice]] = {}
        self._names: list[str] = []
        self._window = _window(inputs, prepare, device)
        for key in inputs.keys:  # windows of a large tensor in order, every task's chunks within each
            slices = list(enumerate(chunk_slices(inputs.numel(key))))
            step = self._window if self._window and inputs.numel(key) > self._window else inputs.numel(key)
            for w0 in range(0, inputs.numel(key), max(1, step)):
                for t in range(inputs.num_tasks):
                    for c, sl in slices:
                        if w0 <= sl.start < w0 + step:
                            name = chunk_name(t, key, c)
                            self._index[name] = (t, key, sl)
                            self._names.append(name)
        self._window_at: tuple[int, str, int] | None = None  # (task, tensor, start) of the loaded window
        self._window_base_at: tuple[str, int] | None = None
        self._window_base = self._window_delta = torch.empty(0)
        self._loaded: tuple[int, str] | None = None
        self._base_key: str | None = None
        self._base: torch.Tensor | None = None
        self._delta: torch.Tensor | None = None
        self._masks: dict[tuple[int, str], torch.Tensor | None] = {}
        self._device_mask: torch.Tensor | None = None
        self._buffers = Buffers()  # dropped with the source once the statistics are known

    def names(self) -> Sequence[str]:
        return self._names

    def dtype(self, name: str) -> torch.dtype:
        return self._inputs.compute_dtype(self._index[name][1])

    def numel(self, name: str) -> int:
        sl = self._index[name][2]
        return int(sl.stop - sl.start)

    def values(self, name: str) -> torch.Tensor:
        t, key, sl = self._index[name]
        window = self._window
        if window and self._inputs.numel(key) > window:  # read in windows: every task's, once
            w0 = sl.start // window * window
            if self._window_at != (t, key, w0):
                self._load_window(t, key, w0, min(w0 + window, self._inputs.numel(key)))
            return self._window_delta[sl.start - w0:sl.stop - w0]
        if self._loaded != (t, key):
            self._load(t, key)
        assert self._delta is not None  # set by _load
        return self._delta[sl]

    def sample(self, name: str, step: int) -> torch.Tensor | None:
        """About one delta in ``step`` of a chunk (blocks at seeded offsets), eligible ones only.

        Read from the files without the rest of the tensor; None when that is not possible (a
        ``prepare`` step such as DARE's random drop needs the whole tensor, or an in-memory vector).
        """
        if self._prepare is not None:
            return None
        t, key, sl = self._index[name]
        span = step * SAMPLE_BLOCK
        rng = random.Random(f"{name}/{step}")
        ranges = []
        for start in range(sl.start, sl.stop, span):
            stop = min(start + span, sl.stop)
            block = min(SAMPLE_BLOCK, stop - start)
            offset = start + rng.randrange(stop - start - block + 1)
            if stop - start >= span or rng.random() < (stop - start) / span:  # uniform density at the ends
                ranges.append((offset, offset + block))
        values = self._inputs.sample_delta(t, key, ranges)
        mask = self._mask(t, key)
        if values is None or mask is None or not ranges:
            return values
        keep = torch.cat([mask[a:b] for a, b in ranges])
        return values[keep]

    def eligible(self, name: str) -> torch.Tensor | None:
        t, key, sl = self._index[name]
        mask = self._mask(t, key, on_device=True)
        return None if mask is None else mask[sl]

    def _mask(self, t: int, key: str, on_device: bool = False) -> torch.Tensor | None:
        if (t, key) not in self._masks:
            self._masks = {(t, key): self._inputs.read_mask(t, key)}  # keep one tensor's masks
            self._device_mask = None
        mask = self._masks[(t, key)]
        if not on_device or mask is None or is_cpu(self._device.device):
            return mask
        if self._device_mask is None:
            self._device_mask = self._device.upload("mask", mask)
        return self._device_mask

    def _load_window(self, t: int, key: str, start: int, stop: int) -> None:
        """Task ``t``'s masked delta at entries ``[start, stop)`` of ``key`` (positional reads; the base
        window is kept while the tasks of one window are read, as the base of a whole tensor is)."""
        from mergekit_dpt.merge.reading import Fetched

        inputs, n = self._inputs, stop - start
        if self._window_base_at != (key, start):
            out = inputs.buffers.get("pres0.base", n, inputs.base.dtype(key))  # the merge pass reuses it
            raw = inputs.base.read_range(key, start, stop, out=out)
            self._window_base = inputs.read_base(key, Fetched(key, raw, []))
            self._window_base_at = (key, start)
            if self._progress:
                self._progress(inputs.base_nbytes(key) * n // inputs.numel(key), 0)
        store = inputs.tasks[t].store
        stored = None if store is None else store.read_range(
            key, start, stop, out=inputs.buffers.get(f"pres0.{t}", n, store.dtype(key)))
        tasks: list[torch.Tensor | None] = [stored if i == t else None for i in range(inputs.num_tasks)]
        cdtype = inputs.compute_dtype(key)
        delta = inputs.read_delta(t, key, self._window_base, self._buffers.get("window", n, cdtype),
                                  Fetched(key, self._window_base, tasks))
        mask = inputs.read_mask(t, key, (start, stop))
        if mask is not None:
            delta.mul_(mask)
        self._window_delta, self._window_at = delta, (t, key, start)
        if self._progress:
            self._progress(inputs.task_nbytes(t, key) * n // inputs.numel(key), int(stop == inputs.numel(key)))

    def _load(self, t: int, key: str) -> None:
        inputs = self._inputs
        if self._base_key != key:
            self._base = inputs.read_base(key)
            self._base_key = key
            if self._progress:
                self._progress(inputs.base_nbytes(key), 0)
        assert self._base is not None
        out = self._buffers.get("delta", inputs.numel(key), inputs.compute_dtype(key))
        delta = inputs.read_delta(t, key, self._base, out)
        mask = self._mask(t, key)
        if mask is not None:
            delta.mul_(mask)
        if self._prepare is not None:
            task = TaskTensor(key, t, inputs.shape(key), self._seed, mask)
            delta = self._prepare(delta, task, self._params).reshape(-1)
        self._delta, self._loaded = self._device.upload("delta", delta), (t, key)
        if self._progress:
            self._progress(inputs.task_nbytes(t, key), 1)


def _window(inputs: InputSet, prepare: Any, device: torch.device) -> int | None:
    """Entries per window when large tensors are read in windows (every task's delta of one window
    at a time: memory bounded by the window, each byte read once), or None (whole tensors)."""
    from mergekit_dpt.merge import selection
    from mergekit_dpt.merge.pipeline import piece_numel, pieces_enabled

    if prepare is not None or not is_cpu(device) or not pieces_enabled() or not inputs.can_split():
        return None
    return piece_numel(selection.CHUNK)


def global_selections(
    request: TopK, inputs: InputSet, prepare: Any, params: Any, seed: int, progress: Progress | None = None,
    device: torch.device = CPU,
) -> list[Selection]:
    """The global-scope selections of ``request`` (one per task) in shared streaming passes.

    With a CUDA ``device`` each tensor's delta is uploaded once per pass and the histograms are
    counted there; the selections are the CPU's exactly (integer keys and counts).
    """
    n_scope = sum(inputs.numel(k) for k in inputs.keys)
    source = TaskChunkSource(inputs, prepare, params, seed, progress, device)
    scope_of = {name: int(name.split("/", 1)[0]) for name in source.names()}
    eligible = source.eligible if inputs.has_masks else None
    sizes = scope_sizes(source, scope_of, eligible) if eligible is not None else {
        t: n_scope for t in range(inputs.num_tasks)}
    return _select(request, inputs.num_tasks, n_scope, sizes, source, scope_of, eligible, sampler=source.sample)

