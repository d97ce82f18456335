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
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import torch

from mergekit_dpt.select.keys import exclude_ineligible, key_dtype, key_to_float, magnitude_keys
from mergekit_dpt.select.radix import RankQuery, find_ranks, scope_sizes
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


def sharded_topk(
    local: Mapping[str, torch.Tensor],
    names: Sequence[str],
    count: int,
    comm: Collective,
    eligible: Eligibility = None,
) -> ShardedTopK:
    """The exact top ``count`` eligible coordinates by magnitude of the sharded scope ``names``.

    ``local[name]``: this process's part of tensor ``name`` (see the module docstring; an empty
    tensor when it holds none). Every process must call with the same ``names`` and ``count``.
    """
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
    return ShardedTopK(index, min(count, size), key_to_float(ans.key, kdtype))


def _tie_quota(names: Sequence[str], equal_here: Mapping[str, int], ties: int, comm: Collective) -> dict[str, int]:
    """How many of its threshold-equal keys this process keeps per tensor: the first ``ties`` of the
    scope's equal keys in (tensor, process) order."""
    mine = torch.tensor([equal_here.get(n, 0) for n in names], dtype=torch.int64)
    every = comm.all_gather(mine)  # (world, tensors)
    quota: dict[str, int] = {}
    for j, name in enumerate(names):
        for r, equal in enumerate(every[:, j].tolist()):
            take = min(ties, int(equal))
            ties -= take
            if r == comm.rank and take:
                quota[name] = take
        if ties <= 0:
            break
    return quota


def _chosen(values: torch.Tensor, kdtype: torch.dtype, key: int, ties: int,
            eligible: torch.Tensor | None) -> torch.Tensor:
    keys = magnitude_keys(values, kdtype)
    if eligible is not None:
        exclude_ineligible(keys, eligible)
    keep = keys > key
    if ties:
        keep[torch.nonzero(keys == key).reshape(-1)[:ties]] = True
    return torch.nonzero(keep).reshape(-1)
