"""The two-pass analysis: top-bit histograms, then one pass that counts and resolves thresholds.

Pass 1 histograms the top 16 key bits of every task (per scope). For each task and K, the bucket
holding the threshold follows; every coordinate outside those buckets is classified by a 65536-entry
lookup table (its *level*: how many of the nested K masks hold it). Pass 2 reads every tensor once,
histograms the joint levels of all tasks (with a sign bit per pair) and keeps aside the few
coordinates that sit in a threshold bucket of some task. Those decide the exact thresholds (a sort of
the bucket's members, ties by position) and are then added to the histograms with their exact levels.
The result is identical to the three-pass path (exact selection, then counting); it is used when the
threshold buckets are small, which they are for real task vectors.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import torch

from mergekit_dpt.analysis.overlap import Progress, Tally, _Counts, _Work
from mergekit_dpt.select import (
    RADIX_BITS,
    BucketRank,
    TensorSource,
    TieRule,
    bucket_rank,
    key_bits,
    key_to_float,
    magnitude_keys,
    resolve_bucket,
    top_histograms,
)

BUCKET_LIMIT = 1 << 23  # total threshold-bucket population above which the three-pass path is used
_SIGN_VIEWS = {torch.float32: torch.int32, torch.float64: torch.int64}  # same-width integers: sign bit = sign


@dataclass
class _Plan:
    """Per task and scope: the lookup table and, per K, what decides its threshold."""

    luts: dict[int, torch.Tensor]  # scope -> uint8 code table (2 * certain level + uncertain bit)
    buckets: dict[int, list[int | None]]  # scope -> per K: threshold bucket, or None (keep all / none)
    ranks: dict[int, list[BucketRank]]  # scope -> per K: where its threshold lies
    keep_all: dict[int, list[bool]]


@dataclass
class _Aside:
    """Coordinates in some task's threshold bucket, kept for exact resolution."""

    tensor: list[int] = field(default_factory=list)  # the piece of each chunk below (pieces in position order)
    keys: list[list[torch.Tensor]] = field(default_factory=list)  # per tensor chunk: per task
    codes: list[list[torch.Tensor]] = field(default_factory=list)
    negative: list[list[torch.Tensor]] = field(default_factory=list)
    group: list[str] = field(default_factory=list)


def plan_task(hists: Mapping[int, torch.Tensor], sizes: Mapping[int, int], percents: Sequence[float],
              rule: TieRule, zeros_active: bool = False) -> _Plan | None:
    """Lookup tables of one task; None when its threshold buckets are too full.

    Also None when zeros must stay inactive but a mask reaches into the lowest bucket (which holds the
    zeros): the three-pass path then excludes them exactly.
    """
    luts: dict[int, torch.Tensor] = {}
    buckets: dict[int, list[int | None]] = {}
    ranks: dict[int, list[BucketRank]] = {}
    keep_all: dict[int, list[bool]] = {}
    population = 0
    for scope, counts in hists.items():
        codes = torch.zeros(1 << RADIX_BITS, dtype=torch.int16)
        buckets[scope], ranks[scope], keep_all[scope] = [], [], []
        for percent in percents:
            at = bucket_rank(counts, sizes[scope], percent, rule)
            keep_all[scope].append(at.keep_all)
            if at.keep_all and not zeros_active:
                return None
            bucket = at.bucket
            if bucket is None:
                buckets[scope].append(None)
                ranks[scope].append(at)
                codes += 2 if at.keep_all else 0
                continue
            if bucket == 0 and not zeros_active:
                return None
            population += int(counts[bucket])
            buckets[scope].append(bucket)
            ranks[scope].append(at)
            codes[bucket + 1 :] += 2  # certainly in this K's mask
            codes[bucket] |= 1  # in its threshold bucket: decided later
        luts[scope] = codes.to(torch.uint8)
    if population > BUCKET_LIMIT:
        return None
    return _Plan(luts, buckets, ranks, keep_all)


def fused_counts(
    sources: Sequence[TensorSource],
    names: Sequence[str],
    group_of: Mapping[str, str],
    scope_of: Mapping[str, int],
    sizes: Mapping[int, int],
    percents: Sequence[float],
    rule: TieRule,
    progress: Progress | None = None,
    zeros_active: bool = False,
    finite: bool = False,
) -> tuple[_Counts, list[dict[int, list[float | None]]]] | None:
    """Counts and exact thresholds (per task: scope -> per K) in two passes, or None to fall back.
    ``finite``: the values are known to hold no NaN or Inf (checked by the sources)."""
    num_tasks, num_k = len(sources), len(percents)
    code_base = 2 * num_k + 2
    if code_base ** max(num_tasks, 2) * 2 > 1 << 22:
        return None
    plans, kdtypes = [], []
    for src in sources:
        hists, kdtype = top_histograms(src, scope_of)
        hists = {scope: h.cpu() for scope, h in hists.items()}  # counted on the values' device
        plan = plan_task(hists, sizes, percents, rule, zeros_active)
        if plan is None:
            return None
        plans.append(plan)
        kdtypes.append(kdtype)
    kdtype = torch.int64 if torch.int64 in kdtypes else torch.int32
    exact_signs = zeros_active or not finite
    counts, aside = _count_pass(sources, names, group_of, scope_of, plans, kdtype, num_k, progress, exact_signs)
    thresholds = _resolve(counts, aside, plans, names, scope_of, percents, kdtype, rule)
    return counts, thresholds


def _count_pass(sources: Sequence[TensorSource], names: Sequence[str], group_of: Mapping[str, str],
                scope_of: Mapping[str, int], plans: Sequence[_Plan], kdtype: torch.dtype, num_k: int,
                progress: Progress | None, exact_signs: bool) -> tuple[_Counts, _Aside]:
    counter = _Counter(len(sources), plans, kdtype, num_k, exact_signs)
    with ThreadPoolExecutor(1, "analysis-dots") as pool:
        for index, name in enumerate(names):
            values = [src.values(name).reshape(-1) for src in sources]
            counter.piece(index, scope_of[name], group_of[name], values, pool)
            if progress is not None:
                progress("count", index + 1, len(names))
    counter.tally.flush()
    return counter.counts, counter.aside


class _Counter:
    """The counting pass, piece by piece (scratch buffers reused across pieces)."""

    def __init__(self, num_tasks: int, plans: Sequence[_Plan], kdtype: torch.dtype, num_k: int,
                 exact_signs: bool) -> None:
        self.exact_signs = exact_signs
        self.code_base = 2 * num_k + 2
        self.pairs = list(itertools.combinations(range(num_tasks), 2))
        self.counts = _Counts({}, [np.zeros((len(self.pairs), self.code_base**2 * 2), np.int64)], {},
                              np.zeros((num_tasks, num_tasks)))
        self.aside, self.work, self.tally = _Aside(), _Work(), Tally()
        self.plans, self.kdtype = plans, kdtype
        self.shift = key_bits(kdtype) - RADIX_BITS
        self.luts: dict[tuple[int, int], torch.Tensor] = {}  # the plans' tables on the values' device

    def piece(self, index: int, scope: int, group: str, values: Sequence[torch.Tensor],
              pool: ThreadPoolExecutor) -> None:
        """Count one piece; on the CPU its dot products are taken on ``pool``'s thread meanwhile."""
        n, num_tasks = values[0].numel(), len(values)
        self.work.device = values[0].device
        self.counts.sizes[group] = self.counts.sizes.get(group, 0) + n
        joint = self.counts.joint.setdefault(group, [np.zeros(self.code_base**num_tasks, np.int64)])
        pairs = [(a, b) for a in range(num_tasks) for b in range(a, num_tasks)]
        on_cpu = values[0].device.type == "cpu"
        dots = pool.submit(_dots, values, pairs) if on_cpu else None
        self._count(index, scope, group, joint[0], values)
        for pair, dot in zip(pairs, dots.result() if dots is not None else _dots(values, pairs)):
            self.tally.add(self.counts.dots, pair, dot)

    def _signs(self, t: int, values: torch.Tensor) -> torch.Tensor:
        """What task ``t``'s signs are compared through: ``values < 0`` (bool), or with ``exact_signs``
        off the sign bits themselves (the values as integers, no work). The two differ only on -0.0 and
        NaN, which are never active when zeros are inactive and values finite: the counts that use
        signs (sign agreement of coordinates active in both tasks) are the same."""
        if self.exact_signs or values.dtype not in _SIGN_VIEWS:
            return torch.lt(values, 0, out=self.work.get(f"neg{t}", values.numel(), torch.bool))
        return values.view(_SIGN_VIEWS[values.dtype])

    def _same(self, a: torch.Tensor, b: torch.Tensor, n: int) -> torch.Tensor:
        same = self.work.get("same", n, torch.bool)
        if a.dtype == torch.bool:
            return torch.eq(a, b, out=same)
        return torch.ge(torch.bitwise_xor(a, b, out=self.work.get("xor", n, a.dtype)), 0, out=same)

    def _codes(self, t: int, scope: int, keys: torch.Tensor) -> torch.Tensor:
        work, n = self.work, keys.numel()
        top = torch.bitwise_right_shift(keys, self.shift, out=work.get("top", n, self.kdtype))
        if (t, scope) not in self.luts:
            self.luts[(t, scope)] = self.plans[t].luts[scope].to(work.device)
        return torch.index_select(self.luts[(t, scope)], 0, top, out=work.get(f"code{t}", n, torch.uint8))

    def _count(self, index: int, scope: int, group: str, joint: np.ndarray, values: Sequence[torch.Tensor]) -> None:
        work, n, base = self.work, values[0].numel(), self.code_base
        keys = [magnitude_keys(v, self.kdtype, out=work.get(f"keys{t}", n, self.kdtype)) for t, v in enumerate(values)]
        codes = [self._codes(t, scope, k) for t, k in enumerate(keys)]
        signs = [self._signs(t, v) for t, v in enumerate(values)]
        for p, (a, b) in enumerate(self.pairs):
            hist = _code_pair_hist(codes[a], codes[b], self._same(signs[a], signs[b], n), base, work)
            self.tally.add(self.counts.pairs[0], p, hist)
            if len(values) == 2:
                self.tally.add(joint, (), hist.reshape(base * base, 2).sum(1))
        if len(values) > 2:
            self.tally.add(joint, (), _code_joint_hist(codes, base))
        _set_aside(self.aside, index, group, codes, keys, signs, work)


def _dots(values: Sequence[torch.Tensor], pairs: Sequence[tuple[int, int]]) -> list[torch.Tensor]:
    return [torch.dot(values[a], values[b]) for a, b in pairs]


def _code_pair_hist(a: torch.Tensor, b: torch.Tensor, same: torch.Tensor, base: int, work: _Work) -> torch.Tensor:
    dtype = torch.uint8 if base * base * 2 <= 256 else torch.int64
    index = work.get("pair", a.numel(), dtype)
    torch.mul(a if dtype == torch.uint8 else a.to(dtype), base, out=index)
    index += b
    index *= 2
    index += same
    return torch.bincount(index, minlength=base * base * 2)


def _code_joint_hist(codes: Sequence[torch.Tensor], base: int) -> torch.Tensor:
    index = torch.zeros(codes[0].shape, dtype=torch.int64, device=codes[0].device)
    for code in codes:
        index *= base
        index += code
    return torch.bincount(index, minlength=base ** len(codes))


def _set_aside(aside: _Aside, index: int, group: str, codes: Sequence[torch.Tensor],
               keys: Sequence[torch.Tensor], signs: Sequence[torch.Tensor], work: _Work) -> None:
    flag = work.get("flag", codes[0].numel(), torch.uint8)
    torch.bitwise_and(codes[0], 1, out=flag)
    for code in codes[1:]:
        flag |= code
    flag &= 1
    where = torch.nonzero(flag).reshape(-1)
    if where.numel() == 0:
        return
    aside.tensor.append(index)  # the few set-aside coordinates are resolved on the CPU (no copy there)
    aside.keys.append([k[where].cpu() for k in keys])
    aside.codes.append([c[where].cpu() for c in codes])
    aside.negative.append([(g[where] if g.dtype == torch.bool else g[where] < 0).cpu() for g in signs])
    aside.group.append(group)


def _resolve(counts: _Counts, aside: _Aside, plans: Sequence[_Plan], names: Sequence[str],
             scope_of: Mapping[str, int], percents: Sequence[float], kdtype: torch.dtype,
             rule: TieRule) -> list[dict[int, list[float | None]]]:
    """Exact thresholds from the set-aside coordinates; fold them into level histograms."""
    num_tasks, num_k = len(plans), len(percents)
    shift = key_bits(kdtype) - RADIX_BITS
    scopes = [scope_of[names[i]] for i in aside.tensor]
    # start from the certain part of each code (K masks decided by the lookup table, keep-all K included)
    levels = [[(aside.codes[c][t] >> 1).to(torch.int64) for c in range(len(aside.tensor))]
              for t in range(num_tasks)]
    thresholds: list[dict[int, list[float | None]]] = []
    for t, plan in enumerate(plans):
        per_scope: dict[int, list[float | None]] = {}
        for scope in plan.buckets:
            chunks = [c for c, s in enumerate(scopes) if s == scope]
            per_scope[scope] = []
            for i in range(num_k):
                bucket = plan.buckets[scope][i]
                if bucket is None:
                    per_scope[scope].append(None)
                    continue
                key = _decide(aside, chunks, t, bucket, shift, plan.ranks[scope][i], rule, levels[t])
                per_scope[scope].append(key_to_float(key, kdtype))
        thresholds.append(per_scope)
    _fold(counts, aside, levels, plans, num_k)
    return thresholds


def _decide(aside: _Aside, chunks: Sequence[int], task: int, bucket: int, shift: int,
            at: BucketRank, rule: TieRule, levels: list[torch.Tensor]) -> int:
    """The exact threshold key of one (task, K); adds 1 to ``levels`` of every member it keeps."""
    members = [(c, torch.nonzero((aside.keys[c][task] >> shift) == bucket).reshape(-1)) for c in chunks]
    # chunks are in tensor order and positions ascend: ties go by position
    key, kept = resolve_bucket([aside.keys[c][task][m] for c, m in members], at, rule)
    for (c, m), keep in zip(members, kept):
        levels[c][m[keep]] += 1
    return key


def _fold(counts: _Counts, aside: _Aside, levels: list[list[torch.Tensor]], plans: Sequence[_Plan],
          num_k: int) -> None:
    """Turn code histograms into level histograms and add the set-aside coordinates exactly."""
    num_tasks = len(plans)
    code_base, base = 2 * num_k + 2, num_k + 1
    certain_code = np.arange(0, code_base, 2)  # code 2 * level (no uncertain bit) -> level
    pairs = list(itertools.combinations(range(num_tasks), 2))
    for c in range(len(aside.group)):
        # with three or more tasks a set-aside coordinate may be certain for a pair: take it out of that
        # pair's code histogram (it is added back exactly below)
        for p, (a, b) in enumerate(pairs):
            same = (aside.negative[c][a] == aside.negative[c][b]).to(torch.int64)
            index = (aside.codes[c][a].to(torch.int64) * code_base + aside.codes[c][b]) * 2 + same
            counts.pairs[0][p] -= torch.bincount(index, minlength=code_base * code_base * 2).numpy()
    for group, (hist,) in list(counts.joint.items()):
        grid = hist.reshape((code_base,) * num_tasks)
        counts.joint[group] = [grid[np.ix_(*[certain_code] * num_tasks)].reshape(-1).copy()]
    pair_grid = counts.pairs[0].reshape(len(pairs), code_base, code_base, 2)
    counts.pairs[0] = pair_grid[:, certain_code][:, :, certain_code].reshape(len(pairs), -1).copy()
    for c, group in enumerate(aside.group):
        # a set-aside coordinate may be certain for some tasks: take their level from the code
        lv = [levels[t][c] for t in range(num_tasks)]
        index = torch.zeros_like(lv[0])
        for level in lv:
            index = index * base + level
        counts.joint[group][0] += torch.bincount(index, minlength=base**num_tasks).numpy()
        for p, (a, b) in enumerate(pairs):
            same = (aside.negative[c][a] == aside.negative[c][b]).to(torch.int64)
            pair_index = (lv[a] * base + lv[b]) * 2 + same
            counts.pairs[0][p] += torch.bincount(pair_index, minlength=base * base * 2).numpy()
