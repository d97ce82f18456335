"""One-pass exact selection for sources that can be sampled cheaply (e.g. checkpoint files).

The radix select reads every tensor twice. When a source offers ``sampler(name, step)`` — about one
coordinate in ``step`` of a tensor, read without reading the rest — a sample of each scope places a
conservative lower bracket ``lo`` under the queried rank; one pass then gathers every key >= lo, and
the rank is read off the gathered keys exactly. The bracket is verified: if fewer than ``rank`` keys
reach ``lo`` (the sample misled), that query falls back to the radix passes. Only queries whose
expected gathered set is small (top percentiles, as in sparse merges) are bracketed.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import torch

from mergekit_dpt.select.keys import exclude_ineligible, magnitude_keys
from mergekit_dpt.select.source import Eligibility, TensorSource, eligible_of

Sampler = Callable[[str, int], "torch.Tensor | None"]

SAMPLE_TARGET = 1 << 18  # sampled coordinates per scope
MIN_STEP = 16  # scopes smaller than SAMPLE_TARGET * MIN_STEP are not worth sampling
BRACKET_LIMIT = 1 << 24  # gathered keys (all bracketed queries together) the pass may keep


def _sample_keys(source: TensorSource, sampler: Sampler, names: Sequence[str], scopes: Mapping[str, int],
                 steps: Mapping[int, int], kdtype: torch.dtype) -> dict[int, torch.Tensor] | None:
    pools: dict[int, list[torch.Tensor]] = {}
    for name in names:
        scope = scopes[name]
        if scope not in steps:
            continue
        values = sampler(name, steps[scope])
        if values is None:
            return None
        pools.setdefault(scope, []).append(magnitude_keys(values, kdtype))
    return {s: torch.cat(p) if p else torch.empty(0, dtype=kdtype) for s, p in pools.items()}


def _bracket(pool: torch.Tensor, rank: int, size: int) -> tuple[int, float] | None:
    """(lower key bracket, expected gathered keys) for ``rank`` of a scope of ``size``, or None."""
    m = pool.numel()
    if m == 0:
        return None
    expected_in_sample = m * rank / size
    rs = math.ceil(expected_in_sample * 1.05 + 6 * math.sqrt(expected_in_sample) + 16)
    if rs >= m:
        return None
    lo = int(torch.topk(pool, rs, sorted=True).values[-1])
    return lo, size * rs / m


def bracket_ranks(
    source: TensorSource,
    queries: Sequence[tuple[int, int]],
    scopes: Mapping[str, int],
    sizes: Mapping[int, int],
    eligible: Eligibility,
    sampler: Sampler,
    kdtype: torch.dtype,
) -> dict[int, tuple[int, int, int, dict[str, int]]]:
    """Answers ``index -> (key, greater, equal, equal per tensor)`` for the queries it can bracket."""
    names = list(source.names())
    steps = {s: max(1, n // SAMPLE_TARGET) for s, n in sizes.items() if n >= SAMPLE_TARGET * MIN_STEP}
    if not steps or not any(scope in steps for scope, _ in queries):
        return {}
    pools = _sample_keys(source, sampler, names, scopes, steps, kdtype)
    if pools is None:
        return {}
    brackets: dict[int, tuple[int, float]] = {}
    for index, (scope, rank) in enumerate(queries):
        found = _bracket(pools[scope], rank, sizes[scope]) if scope in pools else None
        if found is not None:
            brackets[index] = found
    budget, chosen = 0.0, {}
    for index in sorted(brackets, key=lambda i: brackets[i][1]):
        if budget + brackets[index][1] <= BRACKET_LIMIT:
            chosen[index] = brackets[index][0]
            budget += brackets[index][1]
    if not chosen:
        return {}
    floor: dict[int, int] = {}
    for index, lo in chosen.items():
        scope = queries[index][0]
        floor[scope] = min(lo, floor.get(scope, lo))
    gathered = _gather(source, names, scopes, floor, eligible, kdtype)
    return _resolve(queries, chosen, gathered)


def _gather(source: TensorSource, names: Sequence[str], scopes: Mapping[str, int], floor: Mapping[int, int],
            eligible: Eligibility, kdtype: torch.dtype) -> dict[int, list[tuple[str, torch.Tensor]]]:
    """The one pass: every key >= its scope's lowest bracket, per tensor."""
    out: dict[int, list[tuple[str, torch.Tensor]]] = {s: [] for s in floor}
    buffer: torch.Tensor | None = None
    for name in names:
        scope = scopes[name]
        if scope not in floor:
            continue
        values = source.values(name)
        n = values.numel()
        if buffer is None or buffer.numel() < n or buffer.device != values.device:
            buffer = torch.empty(max(n, 1), dtype=kdtype, device=values.device)
        keys = magnitude_keys(values, kdtype, out=buffer)
        mask = eligible_of(eligible, name)
        if mask is not None:
            exclude_ineligible(keys, mask)
        members = keys[keys >= floor[scope]]
        if members.numel():
            out[scope].append((name, members.cpu()))  # few keys; resolved on the CPU (no copy there)
    return out


def _resolve(queries: Sequence[tuple[int, int]], chosen: Mapping[int, int],
             gathered: Mapping[int, list[tuple[str, torch.Tensor]]]) -> dict[int, tuple[int, int, int, dict[str, int]]]:
    answers = {}
    for index, lo in chosen.items():
        scope, rank = queries[index]
        parts = [(name, m[m >= lo]) for name, m in gathered[scope]]
        total = sum(p.numel() for _, p in parts)
        if total < rank:  # the sample placed the bracket too high: the radix passes answer this one
            continue
        pool = torch.cat([p for _, p in parts])
        key = int(torch.kthvalue(pool, pool.numel() - rank + 1).values)  # the rank-th largest, in O(pool)
        per_tensor = {}
        for name, part in parts:
            equal = int((part == key).sum())
            if equal:
                per_tensor[name] = equal
        answers[index] = (key, int((pool > key).sum()), int((pool == key).sum()), per_tensor)
    return answers
