"""Exact top-k over a scope whose tensors are sharded across processes (FSDP-style).

Each process holds one contiguous part of every tensor's flat (row-major) coordinates, parts in
process order: process r's part of tensor ``name`` starts where process r-1's ends (FSDP2's dim-0
sharding has this layout: rank r holds rows ``[r * ceil(d0 / W), ...)``, the last ranks possibly
fewer or none). The *global position order* that breaks ties is then (tensor in ``names`` order,
flat index in the unsharded tensor), which is (tensor, process, local flat index) and does not
depend on the number of processes.

:func:`sharded_topk` counts the local keys into the radix selector's histograms
(:func:`~mergekit_dpt.select.radix.find_ranks` with a ``reduce`` hook), the histograms are summed
over the processes, so every process derives the same threshold key and the same counts above and
at it; one all-gather of the per-tensor counts of threshold-equal keys places the exact-count tie
cut in global position order. Nothing but histograms and one small count matrix leaves a process:
no gradient is gathered. The answer is that of :func:`~mergekit_dpt.select.select_topk` with
``TieRule.EXACT_COUNT`` on the unsharded tensors.

With a ``hint`` (a magnitude believed to lie a little below the k-th largest, as DPT's per-step
requests have: :class:`~mergekit_dpt.select.gather.TopKAllocator` explains the idea) one local pass
gathers the eligible keys at or above it, one all-gather of per-tensor counts sizes them and, when the
scope holds between ``count`` and ``limit`` of them, one all-gather of those few keys lets every process
read the same threshold, the same tie counts per (tensor, process) and the same next hint: two small
collectives and one elementwise pass instead of two histogram passes. Every key above the threshold
and every key equal to it is at or above the hint, so the answer is the same exact one; when the hint
was too high or too low (fewer than ``count`` or more than ``limit`` gathered) the call says so and the
caller retries or uses the histogram passes (``ShardedTopK.gathered`` is False then, ``index`` empty).

:func:`sharded_batch` answers several such requests that each choose among the coordinates the earlier
ones left (DPT's tasks of one step) with the same two all-gathers for all of them: the candidates go
with their local indices, and every process drops the earlier requests' chosen ones before it settles
the next request, exactly as if they had been asked in turn.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace

import torch

from mergekit_dpt.select.keys import exclude_ineligible, key_dtype, key_to_float, magnitude_keys
from mergekit_dpt.select.radix import RankQuery, find_ranks, scope_sizes
from mergekit_dpt.select.request import (
    GATHER_FACTOR,
    GATHER_MIN,
    HINT_BACKOFF,
    HINT_RANK,
    RADIX_BACKOFF,
    RETRY_FACTOR,
)
from mergekit_dpt.select.rules import TieRule, requested_rank
from mergekit_dpt.select.source import Eligibility, MappingSource, eligible_of


@dataclass(frozen=True)
class Collective:
    """How the processes talk: ``all_reduce`` sums an int64 CPU tensor in place; ``all_gather``
    returns the stack (processes first) of every process's int64 CPU tensor of one shape;
    ``rank`` is this process's index (0 .. world - 1)."""

    all_reduce: Callable[[torch.Tensor], None]
    all_gather: Callable[[torch.Tensor], torch.Tensor]
    rank: int


@dataclass(frozen=True)
class ShardedTopK:
    """The chosen local coordinates (sorted flat int64 indices per local tensor, none left out) of
    a sharded top-k; ``count`` and ``threshold`` are those of the whole scope."""

    index: Mapping[str, torch.Tensor]
    count: int
    threshold: float
    gathered: bool = False  # answered from the hinted gather (False with ``candidates`` set: it missed)
    candidates: int = 0  # how many keys the hinted gather found over all processes
    next_hint: float = 0.0  # after a gather: the magnitude of the (8 count)-th largest candidate (or lower)


def sharded_topk(
    local: Mapping[str, torch.Tensor],
    names: Sequence[str],
    count: int,
    comm: Collective,
    eligible: Eligibility = None,
    *,
    hint: float | None = None,
    limit: int | None = None,
) -> ShardedTopK:
    """The exact top ``count`` eligible coordinates by magnitude of the sharded scope ``names``.

    ``local[name]``: this process's part of tensor ``name`` (see the module docstring; an empty
    tensor when it holds none). Every process must call with the same ``names``, ``count``, ``hint``
    and ``limit``. With ``hint`` > 0, the hinted gather first (module docstring; ``limit``: at most
    this many candidates, default ``max(16 count, 65536)``), retried once with the hint / 16, then the
    histogram passes; ``next_hint`` is what to pass next time (the same on every process).
    """
    cap = max(GATHER_FACTOR * count, GATHER_MIN) if limit is None else limit
    for attempt in (hint, hint * RETRY_FACTOR) if hint is not None and count > 0 else ():
        if not attempt > 0.0:  # also catches NaN
            break
        found = _hinted(local, names, count, comm, eligible, attempt, cap)
        if found.gathered:
            return found
        if found.candidates > cap:
            break
    source = MappingSource(local, names)
    scopes = dict.fromkeys(names, 0)
    size = scope_sizes(source, scopes, eligible, comm.all_reduce).get(0, 0)
    kdtype = key_dtype(source.dtype(n) for n in names)
    rank = requested_rank(count, size, TieRule.EXACT_COUNT)
    if rank is None:
        return ShardedTopK({}, 0, 0.0)
    ans = find_ranks(source, [RankQuery(0, rank)], scopes, eligible, reduce=comm.all_reduce)[0]
    quota = _tie_quota(names, ans.equal_per_tensor, count - ans.num_greater, comm)
    index = {}
    for name in names:
        chosen = _chosen(local[name], kdtype, ans.key, quota.get(name, 0), eligible_of(eligible, name))
        if chosen.numel():
            index[name] = chosen
    threshold = key_to_float(ans.key, kdtype)
    return ShardedTopK(index, min(count, size), threshold, next_hint=threshold * RADIX_BACKOFF)


def _tie_quota(names: Sequence[str], equal_here: Mapping[str, int], ties: int, comm: Collective) -> dict[str, int]:
    """How many of its threshold-equal keys this process keeps per tensor: the first ``ties`` of the
    scope's equal keys in (tensor, process) order."""
    mine = torch.tensor([equal_here.get(n, 0) for n in names], dtype=torch.int64)
    return _quota(names, comm.all_gather(mine), ties, comm.rank)  # (world, tensors) counts


def _chosen(values: torch.Tensor, kdtype: torch.dtype, key: int, ties: int,
            eligible: torch.Tensor | None) -> torch.Tensor:
    keys = magnitude_keys(values, kdtype)
    if eligible is not None:
        exclude_ineligible(keys, eligible)
    keep = keys > key
    if ties:
        keep[torch.nonzero(keys == key).reshape(-1)[:ties]] = True
    return torch.nonzero(keep).reshape(-1)




def local_candidates(local: Mapping[str, torch.Tensor], names: Sequence[str], eligible: Eligibility,
                     hint: float) -> tuple[torch.dtype, list[torch.Tensor], list[torch.Tensor]]:
    """(key dtype, per tensor: the local flat indices of the eligible keys >= ``hint``, those keys)."""
    kdtype = key_dtype(local[n].dtype for n in names)
    hint_key = int(torch.tensor([hint], dtype=torch.float64 if kdtype == torch.int64 else torch.float32)
                   .view(kdtype)[0])
    index, keys = [], []
    for name in names:
        flat = magnitude_keys(local[name], kdtype)
        above = flat >= hint_key
        mask = eligible_of(eligible, name)
        if mask is not None:
            above &= mask.reshape(-1)
        where = torch.nonzero(above).reshape(-1)
        index.append(where)
        keys.append(flat[where])
    return kdtype, index, keys


def _hinted(local: Mapping[str, torch.Tensor], names: Sequence[str], count: int, comm: Collective,
            eligible: Eligibility, hint: float, limit: int) -> ShardedTopK:
    kdtype, index, keys = local_candidates(local, names, eligible, hint)
    sizes = comm.all_gather(torch.tensor([k.numel() for k in keys], dtype=torch.int64).cpu())  # (world, tensors)
    total = int(sizes.sum())
    if not count <= total <= limit:
        return ShardedTopK({}, 0, 0.0, gathered=False, candidates=total)
    widest = int(sizes.sum(1).max())
    mine = torch.full((widest,), -1, dtype=torch.int64)
    mine[: sum(k.numel() for k in keys)] = torch.cat(keys).cpu().long()
    every = comm.all_gather(mine)  # (world, widest): each process's candidates, tensor by tensor
    valid = torch.cat([every[r, : int(sizes[r].sum())] for r in range(every.shape[0])])
    threshold = int(torch.kthvalue(valid, total - count + 1).values)
    ties = count - int((valid > threshold).sum())
    owner = torch.repeat_interleave(torch.arange(sizes.numel()), sizes.reshape(-1))  # rank * tensors + tensor
    equal = torch.bincount(owner[valid == threshold], minlength=sizes.numel()).reshape(sizes.shape)
    quota = _quota(names, equal, ties, comm.rank)
    chosen = {}
    for name, where, cand in zip(names, index, keys):
        keep = cand > threshold
        take = quota.get(name, 0)
        if take:
            keep[torch.nonzero(cand == threshold).reshape(-1)[:take]] = True
        if bool(keep.any()):
            chosen[name] = where[keep]
    if total >= HINT_RANK * count:
        next_hint = key_to_float(int(torch.kthvalue(valid, total - HINT_RANK * count + 1).values), kdtype)
    else:
        next_hint = hint * HINT_BACKOFF
    return ShardedTopK(chosen, count, key_to_float(threshold, kdtype), gathered=True, candidates=total,
                       next_hint=next_hint)


def _quota(names: Sequence[str], every: torch.Tensor, ties: int, rank: int) -> dict[str, int]:
    """How many threshold-equal keys ``rank`` keeps per tensor: the first ``ties`` of the scope's equal
    keys in (tensor, process) order; ``every[r, j]``: process r's equal keys in tensor j."""
    quota: dict[str, int] = {}
    for j, name in enumerate(names):
        for r, equal in enumerate(every[:, j].tolist()):
            take = min(ties, int(equal))
            ties -= take
            if r == rank and take:
                quota[name] = take
        if ties <= 0:
            break
    return quota


@dataclass(frozen=True)
class FreshRequest:
    """One request of :func:`sharded_batch`: the top ``count`` of ``eligible`` (as it is before the
    batch) by the magnitude of ``local``, gathered at or above ``hint`` (at most ``limit`` candidates)."""

    local: Mapping[str, torch.Tensor]
    count: int
    eligible: Eligibility
    hint: float
    limit: int


_SPAN = 1 << 40  # a candidate's id: (tensor * world + process) * _SPAN + local flat index


def sharded_batch(requests: Sequence[FreshRequest], names: Sequence[str], comm: Collective) -> list[ShardedTopK]:
    """The answers of the longest prefix of ``requests`` that their hinted gathers settle, as if each
    were asked in turn after the earlier ones' coordinates left its pool (DPT's new coordinates of
    every task of a step), in two all-gathers for the whole batch: the per-request, per-tensor counts,
    then every request's candidate keys with their local indices. Every process then derives, request
    after request, the same answers :func:`sharded_topk` would give in turn (the earlier requests'
    chosen candidates dropped, same threshold, tie cut by global position and next hint). A request
    with no hint, too few or too many candidates ends the prefix: it and the later ones go in turn."""
    gathered = []
    for req in requests:
        if not req.hint > 0.0 or req.count <= 0:
            break
        kdtype, index, keys = local_candidates(req.local, names, req.eligible, req.hint)
        gathered.append((index, keys))
    if not gathered:
        return []
    sizes = comm.all_gather(torch.tensor([[k.numel() for k in keys] for _, keys in gathered], dtype=torch.int64))
    supersets = sizes.sum(dim=(0, 2)).tolist()  # (world, requests, tensors) -> per request
    asked = next((j for j, n in enumerate(supersets) if not requests[j].count <= n <= requests[j].limit),
                 len(gathered))
    if asked == 0:
        return []
    mine = torch.full((2, int(sizes[:, :asked].sum(dim=(1, 2)).max())), -1, dtype=torch.int64)
    flat = [(k, i) for index, keys in gathered[:asked] for k, i in zip(keys, index)]
    n_mine = sum(k.numel() for k, _ in flat)
    if n_mine:
        mine[0, :n_mine] = torch.cat([k for k, _ in flat]).cpu().long()
        mine[1, :n_mine] = torch.cat([i for _, i in flat]).cpu()
    every = comm.all_gather(mine)  # (world, 2, widest): keys and local indices, request by request, tensor by tensor
    segments = [every[r, :, : int(sizes[r, :asked].sum())].split(sizes[r, :asked].reshape(-1).tolist(), dim=1)
                for r in range(every.shape[0])]
    out: list[ShardedTopK] = []
    taken = torch.empty(0, dtype=torch.int64)
    for j in range(asked):
        found = _settle_fresh(requests[j], j, names, segments, taken, comm.rank, kdtype)
        if found is None:
            break
        answer, chosen = found
        out.append(answer)
        taken = torch.cat([taken, chosen])
    return _to_device(out, gathered[0][0][0].device if names else torch.device("cpu"))


def _to_device(answers: list[ShardedTopK], device: torch.device) -> list[ShardedTopK]:
    """The answers with their local indices on ``device`` (where the shards are), in one copy."""
    parts = [i for a in answers for i in a.index.values()]
    if device.type == "cpu" or not parts:
        return answers
    moved = iter(torch.cat(parts).to(device).split([i.numel() for i in parts]))
    return [replace(a, index={n: next(moved) for n in a.index}) for a in answers]


def _settle_fresh(req: FreshRequest, j: int, names: Sequence[str], segments: Sequence[Sequence[torch.Tensor]],
                  taken: torch.Tensor, rank: int, kdtype: torch.dtype) -> tuple[ShardedTopK, torch.Tensor] | None:
    """Request ``j`` of :func:`sharded_batch` from every process's candidates less ``taken`` (ids):
    the answer and the ids it chose, or None when the candidates left are not in [count, limit]."""
    world, tensors = len(segments), len(names)
    keys, ids, owner = [], [], []
    for r in range(world):  # (process, tensor, local index) order, as _hinted gathers them
        for t in range(tensors):
            seg = segments[r][j * tensors + t]
            keys.append(seg[0])
            ids.append((t * world + r) * _SPAN + seg[1])
            owner.append(torch.full((seg.shape[1],), r * tensors + t, dtype=torch.int64))
    valid, cand, who = torch.cat(keys), torch.cat(ids), torch.cat(owner)
    if taken.numel():
        left = ~torch.isin(cand, taken)
        valid, cand, who = valid[left], cand[left], who[left]
    total, count = valid.numel(), req.count
    if not count <= total <= req.limit:
        return None
    threshold = int(torch.kthvalue(valid, total - count + 1).values)
    keep = valid > threshold
    ties = count - int(keep.sum())
    equal = torch.bincount(who[valid == threshold], minlength=world * tensors).reshape(world, tensors)
    for r in range(world):
        for name, take in _quota(names, equal, ties, r).items():
            at = torch.nonzero((who == r * tensors + names.index(name)) & (valid == threshold)).reshape(-1)
            keep[at[:take]] = True
    chosen = {}
    for t, name in enumerate(names):
        mine = cand[keep & (who == rank * tensors + t)] % _SPAN
        if mine.numel():
            chosen[name] = mine
    if total >= HINT_RANK * count:
        next_hint = key_to_float(int(torch.kthvalue(valid, total - HINT_RANK * count + 1).values), kdtype)
    else:
        next_hint = req.hint * HINT_BACKOFF
    answer = ShardedTopK(chosen, count, key_to_float(threshold, kdtype), gathered=True, candidates=total,
                         next_hint=next_hint)
    return answer, cand[keep]
