"""Exact k-th largest magnitudes over many tensors, streamed, without concatenating them.

A radix select over the integer keys of :mod:`mergekit_dpt.select.keys`. The first pass builds a
histogram of the top 16 key bits of every tensor of a scope; the bucket holding the rank-r key
follows from cumulative counts. Each later pass either gathers that bucket's members (when few) and
finishes with an in-memory sort, or histograms the next 16 bits among them. float32 scopes finish in
two passes, float64 in at most four; any number of ranks and scopes share the same passes.

The answer is bit-identical to sorting all magnitudes of the scope and reading the r-th largest.
Besides the key, it reports how many keys are greater and equal, and how many equal keys each tensor
holds, so exact-count masks can break ties by position without another pass.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache

import torch

from mergekit_dpt.buffers import Buffers
from mergekit_dpt.select.bracket import Sampler, bracket_ranks
from mergekit_dpt.select.keys import exclude_ineligible, key_bits, key_dtype, magnitude_keys
from mergekit_dpt.select.source import Eligibility, TensorSource, eligible_of

RADIX_BITS = 16
GATHER_LIMIT = 1 << 22  # bucket populations up to this many keys are sorted in memory
_HIST_CHUNK = 1 << 20  # small tensors' histogram indices are pooled to this size before bincount

Reduce = Callable[[torch.Tensor], None]  # sums an int64 CPU tensor over the processes, in place


@dataclass(frozen=True)
class RankQuery:
    """Find the ``rank``-th largest magnitude (1 = largest) of scope ``scope``."""

    scope: int
    rank: int


@dataclass(frozen=True)
class RankAnswer:
    """The key at the queried rank, with the counts that place it."""

    key: int
    num_greater: int
    num_equal: int
    equal_per_tensor: Mapping[str, int]


@dataclass
class _State:
    query: RankQuery
    remaining: int  # rank within the current prefix bucket
    prefix: int = 0
    decided: int = 0  # number of top key bits fixed by ``prefix``
    population: int = 0  # keys inside the current prefix bucket
    greater: int = 0  # keys above the current bucket
    candidates: list[torch.Tensor] = field(default_factory=list)
    candidate_names: list[str] = field(default_factory=list)
    tensor_hists: dict[str, tuple[torch.Tensor, torch.Tensor]] = field(default_factory=dict)
    answer: RankAnswer | None = None


class _Workspace(Buffers):
    """Reusable scratch buffers of one selection, with the scope's key dtype."""

    def __init__(self, kdtype: torch.dtype) -> None:
        super().__init__()
        self.kdtype = kdtype
        self.device = torch.device("cpu")  # where the current tensor's keys live (set per tensor)

    def get(self, name: str, n: int, dtype: torch.dtype) -> torch.Tensor:
        if self.device.type == "cpu":
            return super().get(name, n, dtype)
        buf = self._bufs.get((name, dtype))
        if buf is None or buf.numel() < n or buf.device != self.device:
            buf = self._bufs[(name, dtype)] = torch.empty(max(n, 1), dtype=dtype, device=self.device)
        return buf[:n]


@lru_cache(maxsize=1)
def _pool() -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=max(1, torch.get_num_threads()), thread_name_prefix="bincount")


def bincount(index: torch.Tensor, bins: int) -> torch.Tensor:
    """``torch.bincount`` split over threads (it runs on one core; the GIL is released inside)."""
    workers = max(1, torch.get_num_threads())
    if workers == 1 or index.numel() < _HIST_CHUNK or index.device.type != "cpu":
        return torch.bincount(index, minlength=bins)
    parts = index.tensor_split(workers)
    futures = [_pool().submit(torch.bincount, part, None, bins) for part in parts]
    total = futures[0].result()
    for fut in futures[1:]:
        total += fut.result()
    return total


class _Histogram:
    """A histogram of ``bins`` bins fed with index tensors; small ones are pooled in one buffer."""

    def __init__(self, bins: int) -> None:
        self.bins = bins
        self.counts = torch.zeros(bins, dtype=torch.int64)
        self._pool: torch.Tensor | None = None
        self._used = 0

    def add(self, index: torch.Tensor) -> None:
        n = index.numel()
        if self.counts.device != index.device:  # counted where the keys are (a GPU's histograms stay there)
            self.counts = self.counts.to(index.device)
        if n >= _HIST_CHUNK:
            self.counts += bincount(index, self.bins)
            return
        if self._pool is None or self._pool.dtype != index.dtype or self._pool.device != index.device:
            self.flush()
            self._pool = torch.empty(_HIST_CHUNK, dtype=index.dtype, device=index.device)
        if self._used + n > _HIST_CHUNK:
            self.flush()
        self._pool[self._used : self._used + n] = index
        self._used += n

    def flush(self) -> torch.Tensor:
        if self._pool is not None and self._used:
            self.counts += bincount(self._pool[: self._used], self.bins)
            self._used = 0
        return self.counts


def scope_sizes(
    source: TensorSource, scope_of: Mapping[str, int], eligible: Eligibility = None, reduce: Reduce | None = None
) -> dict[int, int]:
    """Number of eligible coordinates per scope (reads eligibility masks, never tensor data);
    with ``reduce``, summed over the processes (every process must hold the same scope ids)."""
    sizes: dict[int, int] = {}
    for name in source.names():
        mask = eligible_of(eligible, name)
        n = source.numel(name) if mask is None else int(torch.count_nonzero(mask))
        sizes[scope_of[name]] = sizes.get(scope_of[name], 0) + n
    if reduce is not None:
        order = sorted(set(scope_of.values()))
        total = torch.tensor([sizes.get(s, 0) for s in order], dtype=torch.int64)
        reduce(total)
        sizes = dict(zip(order, (int(v) for v in total.tolist())))
    return sizes


def find_ranks(
    source: TensorSource,
    queries: Sequence[RankQuery],
    scope_of: Mapping[str, int] | None = None,
    eligible: Eligibility = None,
    sampler: Sampler | None = None,
    reduce: Reduce | None = None,
) -> list[RankAnswer]:
    """Answer every query exactly in as few streaming passes as the data allows.

    ``scope_of`` maps tensor names to scope ids (default: one scope 0 holding every tensor).
    Ranks must lie in 1..(eligible size of the scope). With a ``sampler`` (see
    :mod:`mergekit_dpt.select.bracket`), small top percentiles are answered in one pass.

    ``reduce`` (sharded scopes: each process holds a part of every tensor) sums every histogram
    and scope size over the processes in place; every pass is then a histogram pass (float32: two,
    float64: four), so all processes find the same key, ``num_greater`` and ``num_equal`` of the
    whole scope, while ``equal_per_tensor`` counts this process's own keys only. Every process must
    call with the same names, scope ids and queries.
    """
    names = list(source.names())
    scopes = scope_of if scope_of is not None else dict.fromkeys(names, 0)
    sizes = scope_sizes(source, scopes, eligible, reduce)
    states = [_State(q, remaining=q.rank, population=sizes.get(q.scope, 0)) for q in queries]
    for state in states:
        if not 1 <= state.query.rank <= state.population:
            raise ValueError(f"rank {state.query.rank} outside 1..{state.population} of scope {state.query.scope}")
    kdtype = key_dtype(source.dtype(n) for n in names)
    if sampler is not None and reduce is None:
        found = bracket_ranks(source, [(s.query.scope, s.query.rank) for s in states], scopes, sizes, eligible,
                              sampler, kdtype)
        for index, (key, greater, equal, per_tensor) in found.items():
            states[index].answer = RankAnswer(key, greater, equal, per_tensor)
    work = _Workspace(kdtype)
    while any(s.answer is None for s in states):
        _run_pass(source, names, scopes, eligible, [s for s in states if s.answer is None], work, reduce)
    return [s.answer for s in states if s.answer is not None]


def _run_pass(
    source: TensorSource,
    names: Sequence[str],
    scopes: Mapping[str, int],
    eligible: Eligibility,
    states: list[_State],
    work: _Workspace,
    reduce: Reduce | None = None,
) -> None:
    bits = key_bits(work.kdtype)
    top = [s for s in states if s.decided == 0]
    narrow = [s for s in states if s.decided > 0]
    top_scopes = sorted({s.query.scope for s in top})
    hists = {scope: _Histogram((1 << RADIX_BITS) + 1) for scope in top_scopes}
    sub_hists: dict[int, _Histogram] = {}
    for i, s in enumerate(narrow):
        s.tensor_hists = {}
        if s.population > GATHER_LIMIT or reduce is not None:  # sharded: histograms only (they add up)
            sub_hists[i] = _Histogram(1 << min(RADIX_BITS, bits - s.decided))
    for name in names:
        scope = scopes[name]
        wanted = [(i, s) for i, s in enumerate(narrow) if s.query.scope == scope]
        if scope not in hists and not wanted:
            continue
        keys = _keys_of(source, name, eligible, work)
        if scope in hists:
            hists[scope].add(_top_index(keys, bits, work, offset=eligible is not None))
        shifted: dict[int, torch.Tensor] = {}  # one shift per prefix length, shared by the queries
        for i, s in wanted:
            if s.decided not in shifted:
                buf = work.get(f"shifted{s.decided}", keys.numel(), work.kdtype)
                shifted[s.decided] = torch.bitwise_right_shift(keys, bits - s.decided, out=buf)
            _narrow_tensor(name, keys, shifted[s.decided], s, sub_hists.get(i), bits, work)
    if reduce is not None:  # one collective per histogram, in an order every process shares
        for scope in top_scopes:
            reduce(hists[scope].flush())
        for i in sorted(sub_hists):
            reduce(sub_hists[i].flush())
    for s in top:
        counts = hists[s.query.scope].flush()
        _descend(s, counts[1:] if eligible is not None else counts[: 1 << RADIX_BITS], RADIX_BITS, bits)
    for i, s in enumerate(narrow):
        if i in sub_hists:
            _descend(s, sub_hists[i].flush(), min(RADIX_BITS, bits - s.decided), bits)
        else:
            _finish_gathered(s)


def _keys_of(source: TensorSource, name: str, eligible: Eligibility, work: _Workspace) -> torch.Tensor:
    values = source.values(name)
    work.device = values.device
    keys = magnitude_keys(values, work.kdtype, out=work.get("keys", values.numel(), work.kdtype))
    mask = eligible_of(eligible, name)
    if mask is not None:
        exclude_ineligible(keys, mask)
    return keys


def _top_index(keys: torch.Tensor, bits: int, work: _Workspace, offset: bool) -> torch.Tensor:
    """Histogram index: the top 16 bits, plus 1 with ``offset`` so excluded (-1) keys land in bin 0."""
    index = work.get("index", keys.numel(), work.kdtype)
    torch.bitwise_right_shift(keys, bits - RADIX_BITS, out=index)
    if offset:
        index += 1
    return index


def _narrow_tensor(
    name: str,
    keys: torch.Tensor,
    shifted: torch.Tensor,
    state: _State,
    hist: _Histogram | None,
    bits: int,
    work: _Workspace,
) -> None:
    match = work.get("match", keys.numel(), torch.bool)
    torch.eq(shifted, state.prefix, out=match)
    members = keys[match]
    if members.numel() == 0:
        return
    if hist is None:
        state.candidates.append(members)
        state.candidate_names.append(name)
        return
    width = min(RADIX_BITS, bits - state.decided)
    sub = torch.bitwise_and(torch.bitwise_right_shift(members, bits - state.decided - width), (1 << width) - 1)
    hist.add(sub)
    if state.decided + width >= bits:  # last level: remember which tensors hold which low bits
        values, counts = torch.unique(sub, return_counts=True)
        state.tensor_hists[name] = (values, counts)


def _descend(state: _State, counts: torch.Tensor, width: int, bits: int) -> None:
    """Move ``state`` into the bucket of its rank, given the bucket counts of the next bits."""
    descending = counts.cpu().flip(0)  # one copy of a device histogram per descent (none on the CPU)
    cumulative = torch.cumsum(descending, 0)
    pos = int(torch.searchsorted(cumulative, torch.tensor([state.remaining]), right=False)[0])
    above = int(cumulative[pos - 1]) if pos > 0 else 0
    bucket = counts.numel() - 1 - pos
    state.greater += above
    state.remaining -= above
    state.prefix = (state.prefix << width) | bucket
    state.decided += width
    state.population = int(descending[pos])
    state.candidates, state.candidate_names = [], []
    if state.decided >= bits:
        per_tensor = {}
        for name, (values, cnts) in state.tensor_hists.items():
            hit = cnts[values == bucket]
            if hit.numel():
                per_tensor[name] = int(hit[0])
        state.answer = RankAnswer(state.prefix, state.greater, state.population, per_tensor)
    state.tensor_hists = {}


def _finish_gathered(state: _State) -> None:
    pool = torch.cat(state.candidates)
    top = torch.topk(pool, state.remaining, sorted=True).values
    key = int(top[-1])
    greater = int((pool > key).sum())
    per_tensor = {}
    for name, members in zip(state.candidate_names, state.candidates):
        equal = int((members == key).sum())
        if equal:
            per_tensor[name] = equal
    state.answer = RankAnswer(key, state.greater + greater, int((pool == key).sum()), per_tensor)
    state.candidates, state.candidate_names = [], []


Histogram = _Histogram  # public name for callers that build their own streaming passes


def top_histograms(
    source: TensorSource, scope_of: Mapping[str, int], work_dtype: torch.dtype | None = None
) -> tuple[dict[int, torch.Tensor], torch.dtype]:
    """One pass: per scope, the histogram of the top 16 key bits (65536 bins), and the key dtype."""
    names = list(source.names())
    kdtype = work_dtype or key_dtype(source.dtype(n) for n in names)
    bits = key_bits(kdtype)
    work = _Workspace(kdtype)
    hists: dict[int, _Histogram] = {}
    for name in names:
        keys = _keys_of(source, name, None, work)
        hist = hists.setdefault(scope_of[name], _Histogram(1 << RADIX_BITS))
        hist.add(_top_index(keys, bits, work, offset=False))
    return {scope: h.flush() for scope, h in hists.items()}, kdtype


def locate_rank(counts: torch.Tensor, rank: int) -> tuple[int, int, int]:
    """``(bucket, keys above it, rank within it)`` of the ``rank``-th largest key of a histogram."""
    cumulative = torch.cumsum(counts.cpu().flip(0), 0)
    pos = int(torch.searchsorted(cumulative, torch.tensor([rank]), right=False)[0])
    above = int(cumulative[pos - 1]) if pos > 0 else 0
    return counts.numel() - 1 - pos, above, rank - above
