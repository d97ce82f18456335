"""Hinted gather top-k: the exact top-k coordinates of a fixed scope by |grad| among eligible ones.

Used by DPT for its per-step allocation (``mergekit_dpt.dpt.topk`` re-exports it).

The answer is that of :func:`mergekit_dpt.select.select_topk` with ``TieRule.EXACT_COUNT``: exactly k
coordinates, every eligible one strictly above the k-th largest magnitude, then those equal to it in
position order (the order of ``names``, then the flat row-major index). A missing gradient counts as
zeros. Magnitudes are compared through the selector's integer keys, so NaN sorts above +Inf.

Speed. A DPT step asks for a small k (the budget spread over the growth steps) out of millions of
coordinates, and the k-th largest magnitude moves little from one step to the next. The allocator
keeps a *hint* per request stream: a magnitude somewhat below the last threshold. One pass gathers the
eligible coordinates whose magnitude is at least the hint (compare + nonzero, no histogram, no mask
pass). Should the gather grow past its limit, it is pruned to its k largest (and ties) and the hint
raised to the k-th largest for the remaining tensors: nothing pruned can be in the answer, since k
gathered coordinates beat it. When at least k were gathered, every coordinate above the threshold is
among them and the answer follows exactly from the gathered keys. When the hint was too high (fewer
than k), the gather is retried once with a much lower hint, then the streamed radix selection of
:mod:`mergekit_dpt.select` answers. The hint changes the speed only, never the result;
``tests/dpt/test_topk.py`` checks every path against ``select_topk``.

Host syncs. On a device every ``nonzero``, boolean index or ``int(tensor)`` waits for the stream.
For gradients on a device the gather reads each tensor's candidates with ``nonzero_static`` at a
size fixed beforehand (``min(numel, limit)``), places the exact cut on the device (k-th value by
``topk``, ties by a cumulative count in position order, the chosen positions by one more
``nonzero_static`` of size k) and brings back the candidates' total, the threshold, the next hint and
the per-tensor counts in one sync: one per request, whatever the number of tensors
(``tests/dpt/test_syncs.py`` counts them). :meth:`TopKAllocator.select_all` does the same for a batch
of requests that depend on each other (a DPT step's tasks, in turn) in one sync for the whole batch
(:mod:`mergekit_dpt.select.batch`). Only a hint that gathers too few or too many (then a retry, the
pruned gather or the radix fallback) syncs more.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import torch

from mergekit_dpt.select.batch import answer_on_device, cut, settle
from mergekit_dpt.select.keys import key_dtype, key_to_float, magnitude_keys
from mergekit_dpt.select.request import (
    GATHER_FACTOR,
    GATHER_MIN,
    HINT_BACKOFF,
    HINT_RANK,
    RADIX_BACKOFF,
    RETRY_FACTOR,
    Allocation,
    EligiblePool,
    Request,
)
from mergekit_dpt.select.request import key_of as _key_of
from mergekit_dpt.select.selection import select_topk
from mergekit_dpt.select.source import MappingSource

__all__ = ["GATHER_FACTOR", "GATHER_MIN", "HINT_BACKOFF", "HINT_RANK", "RADIX_BACKOFF", "RETRY_FACTOR",
           "Allocation", "EligiblePool", "Request", "TopKAllocator"]


@dataclass
class _Gathered:
    names: list[str]
    index: list[torch.Tensor]
    keys: list[torch.Tensor]
    total: int
    hint_key: int  # the lowest key still gathered (raised by pruning)

    def prune(self, count: int) -> bool:
        """Keep only keys >= the count-th largest; False when ties leave it as large as before."""
        threshold = int(torch.kthvalue(torch.cat(self.keys).cpu(), self.total - count + 1).values)
        kept = [keys >= threshold for keys in self.keys]
        total = sum(int(k.sum()) for k in kept)
        if total == self.total:
            return False
        self.index = [i[k] for i, k in zip(self.index, kept)]
        self.keys = [v[k] for v, k in zip(self.keys, kept)]
        self.total, self.hint_key = total, threshold
        return True


class TopKAllocator:
    """Exact top-k requests over a fixed scope of tensors, with per-stream hints.

    ``gather_factor`` and ``gather_min`` bound a gather before it is pruned (see the module
    docstring); they change the speed only, never the answer. ``few_syncs``: answer the hinted
    gather with one host sync per request whatever the number of tensors (default: for gradients on
    a device such as cuda; the CPU path, with no syncs to save, avoids its second elementwise pass).
    """

    def __init__(
        self, names: Sequence[str], shapes: Mapping[str, torch.Size], dtypes: Mapping[str, torch.dtype], *,
        gather_factor: int = GATHER_FACTOR, gather_min: int = GATHER_MIN, few_syncs: bool | None = None,
    ) -> None:
        self.names = list(names)
        self.shapes = dict(shapes)
        self.kdtype = key_dtype(dtypes[n] for n in self.names)
        self.hints: dict[str, float] = {}  # per request stream (saved with a training state)
        self.gather_factor, self.gather_min = gather_factor, gather_min
        self.few_syncs = few_syncs  # None: the one-sync gather for gradients off the CPU
        self._scratch: dict[torch.dtype, torch.Tensor] = {}
        self._layouts: dict[tuple[tuple[int, ...], torch.device], torch.Tensor] = {}
        self._claims: torch.Tensor | None = None
        self.offsets = dict(zip(self.names, itertools.accumulate((self.shapes[n].numel() for n in self.names),
                                                                 initial=0)))

    def select(
        self, grads: Mapping[str, torch.Tensor | None], count: int, pool: EligiblePool, stream: str
    ) -> Allocation:
        """The top ``count`` eligible coordinates by |grad|; ``stream`` names the hint to use and update."""
        if count <= 0:
            return Allocation({}, 0, 0.0, True)
        hint = self.hints.get(stream, 0.0)
        limit = max(self.gather_factor * count, self.gather_min)
        for attempt in (hint, hint * RETRY_FACTOR):
            if not attempt > 0.0:  # also catches NaN
                break
            if self._device_path(grads):
                found = self._few_syncs(grads, _key_of(attempt, self.kdtype), count, pool, limit)
                if not isinstance(found, int):
                    self.hints[stream] = found[1]
                    return found[0]
                if found < count:
                    continue  # too few: retry lower
            gathered = self._gather(grads, attempt, count, pool, limit)  # (on a device: too many, pruned)
            if gathered is None:  # a tie too large to prune: let the radix selection handle it
                break
            if gathered.total >= count:
                alloc, next_hint = _from_gathered(gathered, count, self.kdtype)
                self.hints[stream] = next_hint
                return alloc
        alloc = self._radix(grads, count, pool)
        self.hints[stream] = alloc.threshold * RADIX_BACKOFF
        return alloc

    def _device_path(self, grads: Mapping[str, torch.Tensor | None]) -> bool:
        if self.few_syncs is not None:
            return self.few_syncs
        return any(g is not None and g.device.type != "cpu" for g in grads.values())

    def _few_syncs(self, grads: Mapping[str, torch.Tensor | None], hint_key: int, count: int, pool: EligiblePool,
                   limit: int) -> tuple[Allocation, float] | int:
        """The hinted gather in one host sync, whatever the number of tensors (for devices, where a
        sync stalls the stream): :func:`mergekit_dpt.select.batch.cut` places the answer on the device
        (every shape known beforehand), one ``tolist`` brings back the candidates' total, the threshold,
        the next hint and the per-tensor counts. Returns the answer and the next hint, or the number of
        candidates when it is not in ``[count, limit]`` (the caller falls back)."""
        placed = cut(self, Request(grads, count, pool, "", ""), hint_key, limit)
        if placed is None:
            return 0
        return settle(placed, placed.stats.tolist(), self.kdtype)  # the sync

    def select_all(self, requests: Sequence[Request], apply: Callable[[Request, Allocation], None]) -> None:
        """Answer ``requests`` in order as :class:`Request` says (each seeing what the earlier ones
        took) and hand each answer to ``apply`` in that order; ``apply`` must record it in the pools
        (add it to the masks) before the next request is asked one by one. On the device path every
        request is placed on the device first and one host sync answers them all
        (:mod:`mergekit_dpt.select.batch`); from a request its hint does not settle, and on the CPU
        path, they are asked one by one with :meth:`select`. The answers are those of :meth:`select`."""
        answered: list[tuple[Allocation, float | None]] = []
        if any(r.count > 0 and self._device_path(r.grads) for r in requests):
            answered = answer_on_device(self, requests)
        for req, (alloc, hint) in zip(requests, answered):
            if hint is not None:
                self.hints[req.stream] = hint
            apply(req, alloc)
        for req in requests[len(answered):]:
            apply(req, self.select(req.grads, req.count, req.pool, req.stream))

    def bounds(self, sizes: list[int], device: torch.device) -> torch.Tensor:
        """``[0, cumulative sizes]`` on ``device``, made once per layout (no host-to-device copy per step)."""
        key = (tuple(sizes), device)
        if key not in self._layouts:
            self._layouts[key] = torch.tensor([0, *itertools.accumulate(sizes)], device=device)
        return self._layouts[key]

    def claims_buffer(self, n: int, device: torch.device) -> torch.Tensor:
        """The batched path's scratch of ``n`` owner ids (:class:`mergekit_dpt.select.batch.Claims`), reused."""
        if self._claims is None or self._claims.numel() != n or self._claims.device != device:
            self._claims = torch.empty(n, dtype=torch.uint8, device=device)
        return self._claims

    def candidates(self, name: str, grad: torch.Tensor, hint_key: int,
                   pool: EligiblePool) -> tuple[torch.Tensor, torch.Tensor]:
        """(flat keys, eligible keys >= the hint) of one tensor, in the reused buffers."""
        keys = self._keys(grad.detach())
        above = torch.ge(keys, hint_key, out=self._buffer(torch.bool, keys.numel(), keys.device))
        return keys, above.logical_and_(pool.full(name).reshape(-1))

    def _buffer(self, dtype: torch.dtype, n: int, device: torch.device) -> torch.Tensor:
        """A reused flat scratch buffer (fresh large allocations page-fault on every step)."""
        buf = self._scratch.get(dtype)
        if buf is None or buf.numel() < n or buf.device != device:
            biggest = max(n, max(s.numel() for s in self.shapes.values()))
            buf = self._scratch[dtype] = torch.empty(biggest, dtype=dtype, device=device)
        return buf[:n]

    def _keys(self, grad: torch.Tensor) -> torch.Tensor:
        return magnitude_keys(grad, self.kdtype, out=self._buffer(self.kdtype, grad.numel(), grad.device))

    def _gather(
        self, grads: Mapping[str, torch.Tensor | None], hint: float, count: int, pool: EligiblePool, limit: int
    ) -> _Gathered | None:
        """Eligible coordinates with magnitude >= ``hint`` (pruned to the top ``count`` and ties
        whenever more than ``limit`` were found); None when a tie defeats the pruning."""
        out = _Gathered([], [], [], 0, _key_of(hint, self.kdtype))
        for name in self.names:
            grad = grads.get(name)
            if grad is None:  # zeros: below any positive hint
                continue
            keys = self._keys(grad.detach())
            above = torch.ge(keys, out.hint_key, out=self._buffer(torch.bool, keys.numel(), keys.device))
            index = torch.nonzero(above).reshape(-1)
            if index.numel() == 0:
                continue
            index = index[pool.at(name, index)]
            if index.numel() == 0:
                continue
            out.names.append(name)
            out.index.append(index)
            out.keys.append(keys[index])
            out.total += index.numel()
            if out.total > limit and not out.prune(count):
                return None
        return out

    def _radix(self, grads: Mapping[str, torch.Tensor | None], count: int, pool: EligiblePool) -> Allocation:
        """The streamed radix selection (on CPU copies: the selector's histograms live on the CPU)."""
        filled, eligible, device = {}, {}, torch.device("cpu")
        for name in self.names:
            mask = pool.full(name)
            device = mask.device
            eligible[name] = mask.cpu()
            grad = grads.get(name)
            filled[name] = grad.detach().cpu() if grad is not None else torch.zeros(self.shapes[name])
        sel = select_topk(MappingSource(filled, self.names), count=count, eligible=eligible)
        index = {}
        for name in self.names:
            chosen = torch.nonzero(sel.mask(name, filled[name], eligible[name]).reshape(-1)).reshape(-1)
            if chosen.numel():
                index[name] = chosen.to(device)
        return Allocation(index, sel.kept, float(sel.threshold or 0.0), False)


def _from_gathered(gathered: _Gathered, count: int, kdtype: torch.dtype) -> tuple[Allocation, float]:
    """The exact answer from a gather holding at least ``count`` candidates, and the next hint."""
    pool = torch.cat(gathered.keys)
    total = pool.numel()
    threshold = int(torch.kthvalue(pool.cpu(), total - count + 1).values)
    need = count - int((pool > threshold).sum())
    index: dict[str, torch.Tensor] = {}
    for name, idx, keys in zip(gathered.names, gathered.index, gathered.keys):
        chosen = idx[keys > threshold]
        if need > 0:
            ties = idx[keys == threshold][:need]
            need -= ties.numel()
            chosen = torch.sort(torch.cat([chosen, ties])).values
        if chosen.numel():
            index[name] = chosen
    rank = HINT_RANK * count
    if total >= rank:
        next_hint = key_to_float(int(torch.kthvalue(pool.cpu(), total - rank + 1).values), kdtype)
    else:
        next_hint = key_to_float(gathered.hint_key, kdtype) * HINT_BACKOFF
    return Allocation(index, count, key_to_float(threshold, kdtype), True), next_hint
