"""The streaming merge engine.

One merge = a :class:`MergePlan` (method, validated parameters, weights, seed, opened inputs) run in
passes over the inputs, tensor by tensor:

1. a global top-K selection per task (if the method asks for one): one :func:`select_scoped`
   call, exact (a sampled pass and a gathering pass for float32, whatever the number of tasks);
2. the TIES majority sign (if asked for): one pass;
3. the merge pass: for each tensor, read the base and every task's delta into reused buffers,
   restrict to DPT masks, run the method's ``prepare``, trim every delta to its top-K selection,
   ``combine`` (on flat slices of ``CHUNK`` entries for an ``elementwise`` method, else on the
   whole tensor), add the base, cast to the output dtype, hand to the writer. Written merges
   pipeline it (:mod:`.pipeline`): the next tensor is read while this one is computed and the
   previous one written.

Peak memory is about (tasks + 3) x the largest tensor (inputs read ahead, inputs being merged,
results) plus chunk-sized temporaries for elementwise methods (a whole-tensor method's own
temporaries come on top); nothing scales with the number of tensors. Non-floating tensors, tensors
excluded by ``--include``/``--exclude`` or missing from an input (``--allow-missing``) are copied
from the base; tied aliases are merged once and written again under each name.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any

import torch

from mergekit_dpt.devices import CPU, DeviceBuffers, is_cpu
from mergekit_dpt.errors import ParameterError
from mergekit_dpt.io import TensorInfo
from mergekit_dpt.merge import steps
from mergekit_dpt.merge.context import TaskTensor, TensorStats
from mergekit_dpt.merge.finite import check_merged, shape_of
from mergekit_dpt.merge.pipeline import Schedule, pipeline_enabled
from mergekit_dpt.merge.reading import Fetched, InputSet
from mergekit_dpt.merge.registry import MethodSpec
from mergekit_dpt.merge.selection import chunk_slices, keeps_zeros, selection_mask, shrink_to_selection
from mergekit_dpt.merge.stats import (
    MAJORITY,
    Request,
    Statistics,
    global_selections,
    tensor_selections,
)
from mergekit_dpt.select import Selection

ASYNC_NUMEL: int | None = None  # largest double-buffered tensor (None: see pipeline.Schedule)
DTYPES: dict[str, torch.dtype | None] = {
    "same": None, "float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16,
    "float64": torch.float64,
}


@dataclass(frozen=True)
class ProgressEvent:
    """Where a merge is: bytes and tensors done in the current stage."""

    stage: str  # "statistics" | "sums" | "merging"
    done: int
    total: int
    tensors: int
    tensors_total: int


Progress = Callable[[ProgressEvent], None]
TensorParams = Callable[[str], tuple[Any, tuple[float, ...]]]
"""Per-tensor parameters: tensor name -> (parsed params, weights), for configs whose values vary by tensor."""


@dataclass(frozen=True)
class MergePlan:
    """Everything a merge needs, validated; files are open."""

    spec: MethodSpec
    params: Any
    weights: tuple[float, ...]
    seed: int
    inputs: InputSet
    dtype: str = "same"
    tensor_params: TensorParams | None = None  # None: ``params`` and ``weights`` hold for every tensor
    device: torch.device = CPU  # where tensors are computed (parsed by devices.parse_device)

    def for_tensor(self, key: str) -> tuple[Any, tuple[float, ...]]:
        """The parameters and weights of tensor ``key``."""
        if self.tensor_params is None:
            return self.params, self.weights
        return self.tensor_params(key)

    def output_dtype(self, key: str) -> torch.dtype:
        stored = self.inputs.base.dtype(key)
        forced = DTYPES[self.dtype]
        return forced if forced is not None and stored.is_floating_point else stored

    def request(self) -> Request:
        return self.spec.request(self.params, self.inputs.num_tasks)

    def output_specs(self) -> list[TensorInfo]:
        return [TensorInfo(k, self.inputs.shape(k), self.output_dtype(k)) for k in self.inputs.output_keys()]


class _Meter:
    """Turns byte counts into ProgressEvents for one stage."""

    def __init__(self, progress: Progress | None, stage: str, total: int, tensors_total: int) -> None:
        self.progress, self.stage, self.total, self.tensors_total = progress, stage, total, tensors_total
        self.done = self.tensors = 0

    def __call__(self, nbytes: int, tensors: int = 1) -> None:
        self.done += nbytes
        self.tensors += tensors
        if self.progress is not None:
            self.progress(ProgressEvent(self.stage, self.done, max(self.total, self.done), self.tensors,
                                        max(self.tensors_total, self.tensors)))


def _pass_bytes(inputs: InputSet) -> int:
    return sum(inputs.base_nbytes(k) + sum(inputs.task_nbytes(t, k) for t in range(inputs.num_tasks))
               for k in inputs.keys)


def compute_statistics(plan: MergePlan, progress: Progress | None = None) -> Statistics:
    """The whole-model statistics the method asks for (streaming passes; none for most methods)."""
    request = plan.request()
    stats = Statistics({}, {}, {})
    inputs = plan.inputs
    top_k = request.top_k
    if top_k is not None and top_k.scope == "global":
        meter = _Meter(progress, "statistics", 2 * _pass_bytes(inputs), 2 * len(inputs.keys) * inputs.num_tasks)
        stats.selections = {top_k.label: global_selections(top_k, inputs, plan.spec.prepare, plan.params,
                                                           plan.seed, meter, plan.device)}
    if request.majority_sign:
        meter = _Meter(progress, "sums", _pass_bytes(inputs), len(inputs.keys))
        merger = TensorMerger(plan, stats)
        total = 0.0
        for key in inputs.keys:
            total += merger.majority_contribution(key)
            meter(merger.bytes_of(key))
        stats.sums = {MAJORITY: total}
    return stats


@dataclass
class _Read:
    """One tensor as the engine hands it to a method: flat, compute dtype, in reused buffers."""

    base: torch.Tensor
    deltas: list[torch.Tensor]  # masked, prepared, trimmed (when asked)
    eligible: list[torch.Tensor | None]  # the DPT masks
    selections: list[Selection] | None  # the top-K selection of each task, if asked for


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

    def bytes_of(self, key: str) -> int:
        inputs = self.plan.inputs
        return inputs.base_nbytes(key) + sum(inputs.task_nbytes(t, key) for t in range(inputs.num_tasks))

    def read(self, key: str, fetched: Fetched | None = None) -> _Read:
        """theta_0 and every task's delta of ``key``: masked, prepared, and trimmed if the method asks."""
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
        if selections is not None and self._request(key).trim:
            for t, delta in enumerate(deltas):
                for c, sl in enumerate(chunk_slices(delta.numel())):
                    shrink_to_selection(selections[t], t, key, c, delta[sl])
        return _Read(base, deltas, masks, selections)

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

    def _masks(self, key: str, read: _Read, c: int, sl: slice) -> list[torch.Tensor]:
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
                out.append(selection_mask(read.selections[t], t, key, c, delta[sl], part, self._scratch))
        return out

    def _majority(self) -> float:
        return self.stats.majority_sign() if self.request.majority_sign else 0.0

    def _stats(self, key: str, read: _Read, c: int, sl: slice) -> TensorStats:
        masks = self._masks(key, read, c, sl) if self._request(key).masks else ()
        return TensorStats(key, self.plan.inputs.shape(key), masks, self._majority())

    def _whole_stats(self, key: str, read: _Read) -> TensorStats:
        shape = self.plan.inputs.shape(key)
        masks: list[torch.Tensor] = []
        if self._request(key).masks:
            masks = [torch.empty(read.base.numel(), dtype=torch.bool, device=self.device) for _ in read.deltas]
            for c, sl in enumerate(chunk_slices(read.base.numel())):
                for whole, part in zip(masks, self._masks(key, read, c, sl)):
                    whole[sl] = part
        return TensorStats(key, shape, [m.view(shape) for m in masks], self._majority())

    def merge(self, key: str, slot: str = "0", fetched: Fetched | None = None) -> torch.Tensor:
        """theta_0 + combine(...) for one merged tensor, flat, in the output dtype.

        The result lives in the output buffers of ``slot`` (borrowed until that slot is used again).
        """
        inputs, spec = self.plan.inputs, self.plan.spec
        read = self.read(key, fetched)
        host = inputs.buffer(f"out{slot}", key)
        out = host if is_cpu(self.device) else self._dev.get("out", host.numel(), host.dtype)
        if spec.elementwise:  # bounded temporaries: the method sees slices, the result is the same
            for c, sl in enumerate(chunk_slices(out.numel())):
                part = self._combine(key, read.base[sl], [d[sl] for d in read.deltas], self._stats(key, read, c, sl))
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
        cast = self.plan.inputs.buffer(f"cast{slot}", key, dtype)
        cast.copy_(flat)
        if dtype.is_floating_point:
            self._check_finite(key, cast, [flat], flat.dtype)
        return cast

    def _check_finite(self, key: str, values: torch.Tensor, sources: list[torch.Tensor],
                      cast_from: torch.dtype | None) -> None:
        check_merged(self.plan.spec.name, self.plan.inputs.allow_nonfinite, self.nonfinite, key, values, sources,
                     cast_from)

    def tensors(self, progress: Progress | None = None,
                overlap: bool = False) -> Iterator[tuple[str, torch.Tensor, bool]]:
        """(name, value, sync) for every output tensor, aliases right after their tensor.

        A value is borrowed until the next one is produced. With ``overlap`` (and the pipeline not
        switched off, see :func:`pipeline_enabled`) the merge is pipelined: a reader thread reads the
        next tensor's inputs into its own buffers while this one is computed, and a value stays valid
        while the next one is computed (``sync`` False), so the caller may write it in the background.
        Tensors then come in an order of their own (two of the largest are not computed back to back);
        writers place tensors by name, so the bytes written are the same.
        """
        inputs = self.plan.inputs
        overlap = overlap and pipeline_enabled()
        schedule = Schedule(self._canonical(), [inputs.numel(k) for k in self._canonical()], inputs.num_tasks + 1,
                            overlap, ASYNC_NUMEL)
        meter = _Meter(progress, "merging", _pass_bytes(inputs), len(inputs.output_keys()))
        prefetch = overlap and inputs.can_prefetch()
        reader = ThreadPoolExecutor(1, thread_name_prefix="dptmerge-read") if prefetch else None
        ahead: Future[Fetched] | None = None
        try:
            for index, key in enumerate(schedule.keys):
                slot, nxt = schedule.slot(index), schedule.next_key(index)
                fetched = ahead.result() if ahead is not None else None
                if fetched is None and prefetch and key in self._merged:
                    fetched = inputs.fetch(key, slot)  # no read-ahead possible: read into the slot now
                ahead = None
                if reader is not None and nxt in self._merged and schedule.can_read_ahead(index):
                    ahead = reader.submit(inputs.fetch, nxt, schedule.slot(index + 1))  # read while computing
                value = self.merge(key, slot, fetched) if key in self._merged else self.copy(key, slot)
                yield from self._emit(key, value, not schedule.can_read_ahead(index), meter)
        finally:
            if ahead is not None:
                ahead.cancel()
            if reader is not None:
                reader.shutdown(wait=True)

    def _canonical(self) -> list[str]:
        inputs = self.plan.inputs
        return [k for k in inputs.output_keys() if k not in inputs.aliases]

    def _emit(self, key: str, value: torch.Tensor, sync: bool,
              meter: _Meter) -> Iterator[tuple[str, torch.Tensor, bool]]:
        inputs = self.plan.inputs
        value = value.view(inputs.shape(key))
        aliases = sorted(a for a, c in inputs.aliases.items() if c == key)
        for name in (key, *aliases):
            yield name, value, sync
        meter(self.bytes_of(key) if key in self._merged else 0, 1 + len(aliases))
