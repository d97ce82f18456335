"""The streaming merge engine.

One merge = a :class:`MergePlan` (method, validated parameters, weights, seed, opened inputs) run in
passes over the inputs, tensor by tensor:

1. a global top-K selection per task (if the method asks for one): one :func:`select_scoped`
   call, exact (a sampled pass and a gathering pass for float32, whatever the number of tasks);
   a written elementwise merge folds it into the merge pass instead (a sampled pass brackets each
   threshold; the entries inside a bracket are held and patched at the end: :mod:`.topfold`);
2. the TIES majority sign (if asked for): one pass, unless the merge is written and the method says
   which entries depend on the sign (``MethodSpec.sign_dependent``): the merge pass then counts the
   elected signs itself and the few dependent entries are patched at the end (:mod:`.majority`);
3. the merge pass: for each tensor, read the base and every task's delta into reused buffers,
   restrict to DPT masks, run the method's ``prepare``, trim every delta to its top-K selection,
   ``combine`` (on flat slices of ``CHUNK`` entries for an ``elementwise`` method, else on the
   whole tensor), add the base, cast to the output dtype, hand to the writer. Written merges
   pipeline it (:mod:`.pipeline`): the next tensor is read while this one is computed and the
   previous one written.

A written merge of an elementwise method without ``prepare`` and with a global (or no) selection
reads, computes and writes every tensor larger than ``pipeline.PIECE_NUMEL`` entries in flat pieces of that
size (positional reads into reused buffers; the writer places each piece at its offset): peak
memory is then about (tasks + 3) x 2 x the piece, flat in model size. Other methods read whole
tensors: about (tasks + 3) x the largest tensor (inputs read ahead, inputs being merged, results)
plus chunk-sized temporaries for elementwise methods (a whole-tensor method's own temporaries come
on top). Nothing scales with the number of tensors. Non-floating tensors, tensors
excluded by ``--include``/``--exclude`` or missing from an input (``--allow-missing``) are copied
from the base; tied aliases are merged once and written again under each name.
"""

from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace
from typing import Any

import torch

from mergekit_dpt.devices import DeviceBuffers, is_cpu
from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge import selection, steps
from mergekit_dpt.merge.context import TaskTensor, TensorStats
from mergekit_dpt.merge.finite import check_merged, shape_of
from mergekit_dpt.merge.folding import Folds, Patch, can_fold, can_fold_topk
from mergekit_dpt.merge.passdata import Piece, Read
from mergekit_dpt.merge.pipeline import Schedule, Unit, piece_numel, pieces_enabled, pipeline_enabled, split
from mergekit_dpt.merge.plan import MergePlan, Meter, Progress, pass_bytes
from mergekit_dpt.merge.reading import Fetched
from mergekit_dpt.merge.selection import chunk_slices, keeps_zeros, selection_mask, shrink_to_selection
from mergekit_dpt.merge.stats import MAJORITY, Request, Statistics, global_selections, tensor_selections
from mergekit_dpt.merge.topfold import plan_fold
from mergekit_dpt.select import Selection

__all__ = ["Piece", "Read", "TensorMerger", "can_fold", "compute_statistics"]

ASYNC_NUMEL: int | None = None  # largest double-buffered tensor (None: see pipeline.Schedule)


def compute_statistics(plan: MergePlan, progress: Progress | None = None, fold: bool = False) -> Statistics:
    """The whole-model statistics the method asks for (streaming passes; none for most methods).

    ``fold``: leave what can be folded to the merge pass (:meth:`TensorMerger.start_fold`)."""
    request = plan.request()
    stats = Statistics({}, {}, {})
    inputs = plan.inputs
    top_k = request.top_k
    folded = plan_fold(top_k, inputs) if fold and top_k is not None and can_fold_topk(plan) else None
    if folded is not None:  # provisional selections, resolved by the merge pass (see .topfold)
        stats.selections, stats.folded = {top_k.label: folded.provisional}, folded  # type: ignore[union-attr]
    elif top_k is not None and top_k.scope == "global":
        meter = Meter(progress, "statistics", 2 * pass_bytes(inputs), 2 * len(inputs.keys) * inputs.num_tasks)
        stats.selections = {top_k.label: global_selections(top_k, inputs, plan.spec.prepare, plan.params,
                                                           plan.seed, meter, plan.device)}
    if request.majority_sign and not fold:
        meter = Meter(progress, "sums", pass_bytes(inputs), len(inputs.keys))
        merger = TensorMerger(plan, stats)
        total = 0.0
        for key in inputs.keys:
            total += merger.majority_contribution(key)
            meter(merger.bytes_of(key))
        stats.sums = {MAJORITY: total}
    return stats


class TensorMerger:
    """Merges one tensor at a time into reused buffers (results are borrowed until the next call)."""

    def __init__(self, plan: MergePlan, stats: Statistics) -> None:
        self.plan = plan
        self.stats = stats
        self.request = plan.request()
        self._cache: dict[str, list[Selection]] = stats.tensor_selections  # per-tensor selections (small)
        self.device = plan.device
        self._scratch = DeviceBuffers(plan.device)  # keys and masks (on the device)
        self._dev = DeviceBuffers(plan.device)  # device copies of base, deltas, masks, result
        self.nonfinite: dict[str, dict[str, Any]] = {}  # --allow-nonfinite: tensor -> counts and cause
        self.host_combined: set[str] = set()  # cpu_only methods whose combine ran on the CPU (--device cuda)
        self._merged = set(plan.inputs.keys)
        self.fold: Folds | None = None  # statistics collected while merging (see .folding)
        self._parts: dict[tuple[str, bool], int] = {}  # non-finite counts of tensors merged in pieces

    def bytes_of(self, key: str) -> int:
        inputs = self.plan.inputs
        return inputs.base_nbytes(key) + sum(inputs.task_nbytes(t, key) for t in range(inputs.num_tasks))

    def read(self, key: str, fetched: Fetched | None = None, span: tuple[int, int] | None = None) -> Read:
        """theta_0 and every task's delta of ``key``: masked, prepared, and trimmed if the method asks."""
        if span is not None:
            return self._read_span(key, span, fetched)
        plan, inputs = self.plan, self.plan.inputs
        params = plan.for_tensor(key)[0]
        base = inputs.read_base(key, fetched)
        masks = [inputs.read_mask(t, key) for t in range(inputs.num_tasks)]
        deltas: list[torch.Tensor] = []
        for t in range(inputs.num_tasks):
            delta = inputs.read_delta(t, key, base, inputs.buffer(f"delta{t}", key), fetched)
            mask = masks[t]
            if mask is not None:
                delta.mul_(mask)
            if plan.spec.prepare is not None:
                task = TaskTensor(key, t, inputs.shape(key), plan.seed, mask)
                delta = plan.spec.prepare(delta, task, params).reshape(-1)  # on the CPU: the same draws
            deltas.append(self._dev.upload(f"delta{t}", delta))
        if not is_cpu(self.device):
            base = self._dev.upload("base", base)
            masks = [None if m is None else self._dev.upload(f"mask{t}", m) for t, m in enumerate(masks)]
        selections = self._selections(key, deltas, masks)
        if self.fold is not None:
            self.fold.before_trim(key, 0, base, deltas, masks)
        if selections is not None and self._request(key).trim:
            for t, delta in enumerate(deltas):
                for c, sl in enumerate(chunk_slices(delta.numel())):
                    shrink_to_selection(selections[t], t, key, c, delta[sl])
        return Read(base, deltas, masks, selections)

    def _read_span(self, key: str, span: tuple[int, int], fetched: Fetched | None) -> Read:
        """Entries ``span`` of what :meth:`read` gives (an elementwise method without ``prepare`` and
        with a global or no selection: see :meth:`splittable`)."""
        inputs, (start, stop) = self.plan.inputs, span
        raw = fetched if fetched is not None else inputs.fetch_range(key, "big", start, stop)
        base = inputs.read_base(key, raw)
        cdtype = inputs.compute_dtype(key)
        masks = [inputs.read_mask(t, key, span) for t in range(inputs.num_tasks)]
        deltas = []
        for t in range(inputs.num_tasks):
            delta = inputs.read_delta(t, key, base, inputs.buffers.get(f"delta{t}", stop - start, cdtype), raw)
            mask = masks[t]
            if mask is not None:
                delta.mul_(mask)
            deltas.append(delta)
        selections = self._selections(key, deltas, masks)
        chunk0 = start // selection.CHUNK
        if self.fold is not None:
            self.fold.before_trim(key, start, base, deltas, masks)
        if selections is not None and self._request(key).trim:
            for t, delta in enumerate(deltas):
                for c, sl in enumerate(chunk_slices(delta.numel())):
                    shrink_to_selection(selections[t], t, key, chunk0 + c, delta[sl])
        return Read(base, deltas, masks, selections, chunk0)

    def splittable(self, key: str) -> bool:
        """Whether ``key`` may be merged in pieces (exactly the same result: see the module docstring)."""
        spec = self.plan.spec
        if not (spec.elementwise and spec.prepare is None and is_cpu(self.device) and pieces_enabled()):
            return False
        top_k = self._request(key).top_k
        return (top_k is None or top_k.scope == "global") and self.plan.inputs.can_split()

    def majority_contribution(self, key: str) -> float:
        """This tensor's share of the TIES majority: sum over coordinates of sign(sum_t w_t trimmed_t)."""
        read = self.read(key)
        untrimmed = read.selections is not None and not self.request.trim
        total = 0.0
        on_device = torch.zeros((), dtype=torch.float64, device=self.device) if not is_cpu(self.device) else None
        for c, sl in enumerate(chunk_slices(read.base.numel())):
            parts = []
            for t, (delta, w) in enumerate(zip(read.deltas, self.plan.weights)):
                part = delta[sl]
                if untrimmed:
                    part = part.clone()
                    shrink_to_selection(read.selections[t], t, key, c, part)  # type: ignore[index]
                parts.append(part if w == 1 else part * w)
            signs = steps.elect_sign(parts).sum()  # an integer: exact in float32 and float64 alike
            if on_device is not None:
                on_device += signs  # one host sync per tensor, below
            else:
                total += float(signs)
        return float(on_device) if on_device is not None else total

    def start_fold(self) -> None:
        """Fold the statistics the method asks for into the merge pass (the statistics were computed
        with ``fold``): tensors are merged provisionally until :meth:`finish_fold`."""
        self.fold = Folds(self, self.stats.folded)

    def finish_fold(self) -> Iterator[Patch]:
        """Resolve the folded statistics; (name, flat positions, values in the output dtype) of every
        entry whose merged value differs from the provisional one, aliases included (to be patched)."""
        fold, self.fold = self.fold, None
        if fold is not None:
            yield from fold.finish()
            self.stats.folded = None

    def _request(self, key: str) -> Request:
        """What the method asks for tensor ``key`` (the plan's request unless parameters vary by tensor)."""
        if self.plan.tensor_params is None:
            return self.request
        request = self.plan.spec.request(self.plan.for_tensor(key)[0], self.plan.inputs.num_tasks)
        if request.majority_sign or (request.top_k is not None and request.top_k.scope == "global"):
            raise ParameterError(f"tensor {key!r}: parameters that vary by tensor need per-tensor statistics "
                                 f"(scope=tensor, no global majority sign) for method {self.plan.spec.name!r}")
        return request

    def _selections(self, key: str, deltas: list[torch.Tensor],
                    masks: list[torch.Tensor | None]) -> list[Selection] | None:
        top_k = self._request(key).top_k
        if top_k is None:
            return None
        if top_k.scope == "global":
            return self.stats.selections[top_k.label]
        if key not in self._cache:  # computed once, in the first pass that reaches this tensor
            self._cache[key] = tensor_selections(top_k, key, deltas, masks)
        return self._cache[key]

    def _masks(self, key: str, read: Read, c: int, sl: slice) -> list[torch.Tensor]:
        """The keep-masks of chunk ``c`` (valid until the next chunk)."""
        out = []
        trim = self._request(key).trim
        for t, delta in enumerate(read.deltas):
            eligible = read.eligible[t]
            part = None if eligible is None else eligible[sl]
            if read.selections is None:
                out.append(part if part is not None else
                           torch.ones(sl.stop - sl.start, dtype=torch.bool, device=self.device))
            elif trim and not keeps_zeros(read.selections[t]):
                out.append(delta[sl] != 0)  # a trimmed delta is non-zero exactly where it is kept
            else:
                out.append(selection_mask(read.selections[t], t, key, read.chunk0 + c, delta[sl], part,
                                          self._scratch))
        return out

    def _majority(self) -> float:
        return self.stats.majority_sign() if self.request.majority_sign else 0.0

    def _stats(self, key: str, read: Read, c: int, sl: slice) -> TensorStats:
        masks = self._masks(key, read, c, sl) if self._request(key).masks else ()
        return TensorStats(key, self.plan.inputs.shape(key), masks, self._majority())

    def _whole_stats(self, key: str, read: Read) -> TensorStats:
        shape = self.plan.inputs.shape(key)
        masks: list[torch.Tensor] = []
        if self._request(key).masks:
            masks = [torch.empty(read.base.numel(), dtype=torch.bool, device=self.device) for _ in read.deltas]
            for c, sl in enumerate(chunk_slices(read.base.numel())):
                for whole, part in zip(masks, self._masks(key, read, c, sl)):
                    whole[sl] = part
        return TensorStats(key, shape, [m.view(shape) for m in masks], self._majority())

    def merge(self, key: str, slot: str = "0", fetched: Fetched | None = None,
              span: tuple[int, int] | None = None) -> torch.Tensor:
        """theta_0 + combine(...) for one merged tensor (or its entries ``span``), flat, in the output dtype.

        The result lives in the output buffers of ``slot`` (borrowed until that slot is used again).
        """
        inputs, spec = self.plan.inputs, self.plan.spec
        read = self.read(key, fetched, span)
        host = inputs.buffers.get(f"out{slot}", read.base.numel(), inputs.compute_dtype(key))
        out = host if is_cpu(self.device) else self._dev.get("out", host.numel(), host.dtype)
        if spec.elementwise:  # bounded temporaries: the method sees slices, the result is the same
            for c, sl in enumerate(chunk_slices(out.numel())):
                deltas = [d[sl] for d in read.deltas]
                if self.fold is not None:
                    self.fold.observe(key, read.chunk0 * selection.CHUNK + sl.start, sl, read.base[sl], deltas,
                                      [None if m is None else m[sl] for m in read.eligible])
                part = self._combine(key, read.base[sl], deltas, self._stats(key, read, c, sl))
                torch.add(part, read.base[sl], out=out[sl])
        else:
            shape = inputs.shape(key)
            out.copy_(self._combine(key, read.base.view(shape), [d.view(shape) for d in read.deltas],
                                    self._whole_stats(key, read)))
            out.add_(read.base)
        self._check_finite(key, out, [read.base, *read.deltas], None)
        if out is not host:
            host.copy_(out)  # back to the CPU (the cast and the writer work there)
        return self._cast(key, host, slot)

    def _combine(self, key: str, base: torch.Tensor, deltas: list[torch.Tensor], stats: TensorStats) -> torch.Tensor:
        """The method's merged delta, checked and flat."""
        params, weights = self.plan.for_tensor(key)
        spec = self.plan.spec
        if spec.cpu_only and not is_cpu(self.device):  # declared: its code builds CPU tensors
            self.host_combined.add(spec.name)
            host = replace(stats, masks=[m.cpu() for m in stats.masks])
            result = spec.combine(base.cpu(), [d.cpu() for d in deltas], weights, params, host)
            result = result.to(self.device) if isinstance(result, torch.Tensor) else result
        else:
            result = spec.combine(base, deltas, weights, params, stats)
        if not isinstance(result, torch.Tensor) or result.numel() != base.numel():
            raise ParameterError(f"method {self.plan.spec.name!r} returned a {type(result).__name__} "
                                 f"{shape_of(result)} for tensor {key!r} of shape {list(self.plan.inputs.shape(key))}")
        return result.reshape(-1)

    def copy(self, key: str, slot: str = "0") -> torch.Tensor:
        """A tensor copied from the base, in the output dtype (borrowed like :meth:`merge`)."""
        return self._cast(key, self.plan.inputs.read_copy(key, f"copy{slot}"), slot)

    def _cast(self, key: str, flat: torch.Tensor, slot: str) -> torch.Tensor:
        dtype = self.plan.output_dtype(key)
        if flat.dtype == dtype:
            return flat
        cast = self.plan.inputs.buffers.get(f"cast{slot}", flat.numel(), dtype)
        cast.copy_(flat)
        if dtype.is_floating_point:
            self._check_finite(key, cast, [flat], flat.dtype)
        return cast

    def _check_finite(self, key: str, values: torch.Tensor, sources: list[torch.Tensor],
                      cast_from: torch.dtype | None) -> None:
        numel = self.plan.inputs.numel(key)
        check_merged(self.plan.spec.name, self.plan.inputs.allow_nonfinite, self.nonfinite, key, values, sources,
                     cast_from, self._parts if values.numel() != numel else None, numel)

    def tensors(self, progress: Progress | None = None,
                overlap: bool = False) -> Iterator[tuple[str, torch.Tensor, bool]]:
        """(name, value, sync) for every output tensor, whole (see :meth:`pieces`)."""
        for piece in self.pieces(progress, overlap):
            yield piece.name, piece.value, piece.sync

    def pieces(self, progress: Progress | None = None, overlap: bool = False,
               in_pieces: bool = False) -> Iterator[Piece]:
        """Every output tensor as one or more :class:`Piece`, aliases right after their tensor.

        A value is borrowed until the next one is produced. With ``overlap`` (and the pipeline not
        switched off, see :func:`pipeline_enabled`) the merge is pipelined: a reader thread reads the
        next unit's inputs into its own buffers while this one is computed, and a value stays valid
        while the next one is computed (``sync`` False), so the caller may write it in the background.
        Units then come in an order of their own (two of the largest are not computed back to back);
        writers place them by name and offset, so the bytes written are the same. With ``in_pieces``
        a tensor larger than ``pipeline.PIECE_NUMEL`` entries that :meth:`splittable` allows comes as flat
        pieces of that many entries (memory bounded by the piece, not the tensor; the same values).
        """
        inputs = self.plan.inputs
        overlap = overlap and pipeline_enabled()
        units = self._units(in_pieces)
        by_label = {u.label: u for u in units}
        schedule = Schedule(list(by_label), [self._numel(u) for u in units], inputs.num_tasks + 1, overlap,
                            ASYNC_NUMEL)
        meter = Meter(progress, "merging", pass_bytes(inputs), len(inputs.output_keys()))
        prefetch = overlap and inputs.can_prefetch()
        reader = ThreadPoolExecutor(1, thread_name_prefix="dptmerge-read") if prefetch else None
        ahead: Future[Fetched] | None = None
        left = {k: inputs.numel(k) for k in self._canonical()}
        try:
            for index, label in enumerate(schedule.keys):
                unit, slot, nxt = by_label[label], schedule.slot(index), schedule.next_key(index)
                fetched = ahead.result() if ahead is not None else None
                if fetched is None and prefetch and unit.key in self._merged:
                    fetched = self._fetch(unit, slot)  # no read-ahead possible: read into the slot now
                ahead = None
                if reader is not None and nxt is not None and by_label[nxt].key in self._merged \
                        and schedule.can_read_ahead(index):
                    ahead = reader.submit(self._fetch, by_label[nxt], schedule.slot(index + 1))  # read while computing
                value = (self.merge(unit.key, slot, fetched, unit.span) if unit.key in self._merged
                         else self.copy(unit.key, slot))
                left[unit.key] -= value.numel()
                yield from self._emit(unit, value, not schedule.can_read_ahead(index), meter, left[unit.key] == 0)
        finally:
            if ahead is not None:
                ahead.cancel()
            if reader is not None:
                reader.shutdown(wait=True)

    def _units(self, in_pieces: bool) -> list[Unit]:
        inputs = self.plan.inputs
        piece = piece_numel(selection.CHUNK)
        units: list[Unit] = []
        for key in self._canonical():
            whole = not in_pieces or key not in self._merged or not self.splittable(key)
            units += [Unit(key)] if whole else split(key, inputs.numel(key), piece)
        return units

    def _numel(self, unit: Unit) -> int:
        return self.plan.inputs.numel(unit.key) if unit.stop is None else unit.stop - unit.start

    def _fetch(self, unit: Unit, slot: str) -> Fetched:
        inputs = self.plan.inputs
        return inputs.fetch(unit.key, slot) if unit.stop is None else \
            inputs.fetch_range(unit.key, slot, unit.start, unit.stop)

    def _canonical(self) -> list[str]:
        inputs = self.plan.inputs
        return [k for k in inputs.output_keys() if k not in inputs.aliases]

    def _emit(self, unit: Unit, value: torch.Tensor, sync: bool, meter: Meter, last: bool) -> Iterator[Piece]:
        inputs, key = self.plan.inputs, unit.key
        if unit.stop is None:
            value = value.view(inputs.shape(key))
        aliases = sorted(a for a, c in inputs.aliases.items() if c == key)
        for name in (key, *aliases):
            yield Piece(name, value, None if unit.stop is None else unit.start, sync)
        nbytes = self.bytes_of(key) * value.numel() // max(1, inputs.numel(key)) if key in self._merged else 0
        meter(nbytes, 1 + len(aliases) if last else 0)
