"""The one-read analysis of two task vectors: a sampled bracket, then one pass that counts everything.

A small strided sample of each task (1/64 of the coordinates, in runs) estimates, per scope and K,
the range of top-16-bit key buckets that must hold the exact threshold (a bracket several standard
errors wide). One lookup table per task and scope maps the top 16 bits of a float32 (sign bit
included) straight to a code: the coordinate's level (how many nested K masks hold it surely) and
sign, or "inside some bracket". Every piece is then read once: two table lookups and one add give a
joint index whose histogram holds every count of the coordinates outside all brackets; those inside
one (a few percent) are kept aside. After the pass the bracket members and the counts above each
bracket give the exact top-bits histogram around every threshold, :func:`~mergekit_dpt.select.bucket_rank`
and :func:`~mergekit_dpt.select.resolve_bucket` decide it exactly (ties by position, as everywhere),
and the set-aside coordinates are counted with their exact levels. The results are those of
:func:`~mergekit_dpt.analysis.fused.fused_counts`; when a threshold falls outside its bracket (data
the sample misrepresents) or the case is not covered (float64, other than two tasks, signs that must
tell -0.0 apart), :func:`single_counts` returns None and the caller uses the two-pass path.
"""

from __future__ import annotations

import itertools
import math
import sys
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import torch

from mergekit_dpt.analysis.chunks import ChunkedSource
from mergekit_dpt.analysis.fused import _dots
from mergekit_dpt.analysis.overlap import Progress, Tally, _Counts, _Work
from mergekit_dpt.select import (
    RADIX_BITS,
    TieRule,
    bucket_rank,
    keep_count,
    key_to_float,
    resolve_bucket,
)

MIN_COORDINATES = 1 << 24  # per task: below this the two-pass path is cheap enough
SAMPLE_EVERY = 32  # one coordinate in this many is sampled
SAMPLE_RUN = 8192  # ... in runs of this many consecutive entries
Z_SCORE = 6.0  # bracket half-width in standard errors of the sampled rank
VARIANCE_EVERY = 8  # the runs' variance is estimated on one run in this many
ASIDE_LIMIT = 1 << 24  # set-aside coordinates (both tasks' values kept) beyond which the two-pass path runs
_BINS = 1 << RADIX_BITS


@dataclass
class _Brackets:
    """Per scope and K: the inclusive bucket range [lo, hi] that holds the threshold."""

    lo: dict[int, list[int]]
    hi: dict[int, list[int]]


@dataclass
class _Aside:
    """The coordinates inside some bracket, per scope, in position order."""

    values: dict[int, list[list[torch.Tensor]]] = field(default_factory=dict)  # scope -> per task: chunks
    groups: dict[int, list[int]] = field(default_factory=dict)  # scope -> per chunk: index into groups
    group_scope: dict[str, int] = field(default_factory=dict)
    size: int = 0

    def add(self, scope: int, group: int, values: Sequence[torch.Tensor], where: torch.Tensor) -> None:
        chunks = self.values.setdefault(scope, [[] for _ in values])
        for t, v in enumerate(values):
            chunks[t].append(torch.index_select(v, 0, where))
        self.groups.setdefault(scope, []).append(group)
        self.size += where.numel()


def single_counts(sources: Sequence[ChunkedSource], names: Sequence[str], group_of: Mapping[str, str],
                  scope_of: Mapping[str, int], sizes: Mapping[int, int], percents: Sequence[float],
                  rule: TieRule, progress: Progress | None, zeros_active: bool,
                  finite: bool) -> tuple[_Counts, list[dict[int, list[float | None]]]] | None:
    """Counts and exact thresholds from one read of every piece, or None (use the two-pass path)."""
    if len(sources) != 2 or zeros_active or not finite or sys.byteorder != "little":
        return None
    if any(s.dtype(n) != torch.float32 or s.source.device.type != "cpu" for s in sources for n in names):
        return None
    if min(sizes.values()) < MIN_COORDINATES:
        return None
    brackets = []
    for src in sources:
        found = _brackets(src, scope_of, sizes, percents, rule)
        if found is None:
            return None
        brackets.append(found)
    luts = [{s: _lut(b.lo[s], b.hi[s], len(percents), t) for s in sizes} for t, b in enumerate(brackets)]
    passed = _one_pass(sources, names, group_of, scope_of, luts, len(percents), progress)
    if passed is None:
        return None
    with _one_thread():  # many short ops on the set-aside values: a second OpenMP thread only spins
        return _finish(*passed, brackets, sizes, percents, rule)


@contextmanager
def _one_thread() -> Iterator[None]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@dataclass
class _Sample:
    """One scope's sample: the estimated top-16-bit histogram, and a few runs kept for their variance."""

    estimate: np.ndarray  # float64, 65536 bins: sampled counts scaled to the tensors' sizes
    samples: int
    runs: list[torch.Tensor] = field(default_factory=list)  # buckets of one run in VARIANCE_EVERY


def _sample(source: ChunkedSource, scope_of: Mapping[str, int]) -> dict[int, _Sample]:
    """Per scope: runs of SAMPLE_RUN entries, one every SAMPLE_RUN * SAMPLE_EVERY of each tensor.

    Only small tensors and numpy arithmetic here, so no torch thread pool is woken per tensor."""
    out: dict[int, _Sample] = {}
    vector = source.source
    scope_by_name = {p.name: scope_of[p.label] for p in source.pieces}
    for name in vector.names():
        n = vector.numel(name)
        runs = max(1, n // (SAMPLE_RUN * SAMPLE_EVERY))
        got = [_buckets(vector.read_range(name, start, min(start + SAMPLE_RUN, n)).reshape(-1))
               for start in ((j * n) // runs for j in range(runs))]
        buckets = np.concatenate([g.numpy() for g in got])
        scope = scope_by_name[name]
        if scope not in out:
            out[scope] = _Sample(np.zeros(_BINS), 0)
        sample = out[scope]
        sample.estimate += np.bincount(buckets, minlength=_BINS) * (n / buckets.size)
        sample.samples += buckets.size
        sample.runs.extend(got[::VARIANCE_EVERY])
    return out


def _buckets(values: torch.Tensor) -> torch.Tensor:
    """Top 16 bits of the magnitude keys of float32 ``values`` (int32)."""
    return torch.bitwise_right_shift(values.view(torch.int32), 16).bitwise_and_(0x7FFF)


def _brackets(source: ChunkedSource, scope_of: Mapping[str, int], sizes: Mapping[int, int],
              percents: Sequence[float], rule: TieRule) -> _Brackets | None:
    """The bracket of every (scope, K) from the sample; None when one would reach the zeros' bucket."""
    lo: dict[int, list[int]] = {}
    hi: dict[int, list[int]] = {}
    for scope, sample in _sample(source, scope_of).items():
        size = sizes[scope]
        above = torch.from_numpy(np.cumsum(sample.estimate[::-1]) * (size / sample.estimate.sum()))  # >= bucket
        weight = size / sample.samples
        lo[scope], hi[scope] = [], []
        for percent in percents:
            k = keep_count(size, percent)
            if k == 0 or k >= size:
                return None  # nothing or everything kept: the two-pass path decides those
            q = k / size
            effect = _design_effect(sample.runs, _bucket_at(above, k))
            margin = size * Z_SCORE * math.sqrt(effect * q * (1 - q) / sample.samples) + 4 * weight + 2
            top = _bucket_at(above, k - margin)
            if hi[scope]:
                top = min(top, hi[scope][-1])  # thresholds fall as K grows: so may the bounds above them
            bottom = min(_bucket_at(above, k + margin), top)
            if bottom == 0:
                return None  # the zeros' bucket: the two-pass path decides it
            lo[scope].append(bottom)
            hi[scope].append(top)
    return _Brackets(lo, hi)


def _design_effect(runs: Sequence[torch.Tensor], bucket: int) -> float:
    """How much more the share above ``bucket`` varies between runs than between independent draws
    (at least 1): the runs are contiguous, so neighbouring coordinates alike widen the bracket."""
    counts = torch.tensor([float((r >= bucket).sum()) for r in runs], dtype=torch.float64)
    lengths = torch.tensor([float(r.numel()) for r in runs], dtype=torch.float64)
    share = float(counts.sum() / lengths.sum())
    independent = float(lengths.sum()) * share * (1 - share)
    if independent <= 0:
        return 1.0
    return max(1.0, float(((counts - lengths * share) ** 2).sum()) / independent)


def _bucket_at(above: torch.Tensor, rank: float) -> int:
    """The bucket where the estimated count of keys at or above it first reaches ``rank``."""
    position = int(torch.searchsorted(above, torch.tensor([max(rank, 1.0)], dtype=above.dtype))[0])
    return max(_BINS - 1 - min(position, _BINS - 1), 0)


def _lut(lo: Sequence[int], hi: Sequence[int], num_k: int, task: int) -> torch.Tensor:
    """Codes of every 16-bit pattern (sign bit on top) for task 0 or 1; inside a bracket: ``certain``."""
    levels = num_k + 1
    certain = levels * levels * 4  # joint indices of coordinates outside every bracket are below this
    bucket = torch.arange(_BINS) & 0x7FFF
    negative = (torch.arange(_BINS) >> 15).to(torch.int64)
    level = torch.zeros(_BINS, dtype=torch.int64)
    inside = torch.zeros(_BINS, dtype=torch.bool)
    for low, high in zip(lo, hi):
        level += bucket > high
        inside |= (bucket >= low) & (bucket <= high)
    code = level * (levels * 4) + negative * 2 if task == 0 else level * 4 + negative
    code[inside] = certain
    return code.to(torch.uint8 if 2 * certain < 256 else torch.int16)


def _one_pass(sources: Sequence[ChunkedSource], names: Sequence[str], group_of: Mapping[str, str],
              scope_of: Mapping[str, int], luts: Sequence[Mapping[int, torch.Tensor]], num_k: int,
              progress: Progress | None) -> tuple[_Counts, _Aside, list[str]] | None:
    levels = num_k + 1
    certain = levels * levels * 4
    counts = _Counts({}, [np.zeros((1, levels * levels * 2), np.int64)], {}, np.zeros((2, 2)))
    hists: dict[str, torch.Tensor] = {}
    aside, groups, work, tally = _Aside(), list(dict.fromkeys(group_of[n] for n in names)), _Work(), Tally()
    group_index = {g: i for i, g in enumerate(groups)}
    pairs = [(0, 0), (0, 1), (1, 1)]
    with ThreadPoolExecutor(1, "analysis-dots") as pool:
        for index, name in enumerate(names):
            values = [src.values(name).reshape(-1) for src in sources]
            dots = pool.submit(_dots, values, pairs)
            group, scope = group_of[name], scope_of[name]
            counts.sizes[group] = counts.sizes.get(group, 0) + values[0].numel()
            aside.group_scope[group] = scope
            joint = _joint_index(values, [luts[0][scope], luts[1][scope]], work)
            hist = torch.bincount(joint, minlength=2 * certain + 1)[:certain]
            hists[group] = hist if group not in hists else hists[group].add_(hist)
            where = torch.from_numpy(np.flatnonzero(joint.numpy() >= certain))
            if where.numel():
                aside.add(scope, group_index[group], values, where)
            for pair, dot in zip(pairs, dots.result()):
                tally.add(counts.dots, pair, dot)
            if aside.size > ASIDE_LIMIT:
                return None
            if progress is not None:
                progress("count", index + 1, len(names))
    for group, hist in hists.items():
        grid = hist.reshape(levels, levels, 2, 2).numpy()  # level a, level b, sign a, sign b
        counts.joint[group] = [grid.sum((2, 3)).reshape(-1).astype(np.int64)]
        same = np.stack([grid[:, :, 0, 1] + grid[:, :, 1, 0], grid[:, :, 0, 0] + grid[:, :, 1, 1]], axis=-1)
        counts.pairs[0][0] += same.reshape(-1)
    return counts, aside, groups


def _joint_index(values: Sequence[torch.Tensor], luts: Sequence[torch.Tensor], work: _Work) -> torch.Tensor:
    """code_0[top bits of a] + code_1[top bits of b]: one small integer per coordinate."""
    n = values[0].numel()
    codes = []
    for t, (v, lut) in enumerate(zip(values, luts)):
        top = work.get(f"top{t}", n, torch.int32)
        top.copy_(v.view(torch.uint16)[1::2])  # little-endian: the high half holds sign, exponent, 7 bits
        codes.append(torch.index_select(lut, 0, top, out=work.get(f"code{t}", n, lut.dtype)))
    return codes[0].add_(codes[1])


def _finish(counts: _Counts, aside: _Aside, groups: Sequence[str], brackets: Sequence[_Brackets],
            sizes: Mapping[int, int], percents: Sequence[float],
            rule: TieRule) -> tuple[_Counts, list[dict[int, list[float | None]]]] | None:
    """Exact thresholds from the bracket members; the set-aside coordinates counted exactly."""
    levels = len(percents) + 1
    thresholds: list[dict[int, list[float | None]]] = [{}, {}]
    exact: dict[int, list[torch.Tensor]] = {}
    for scope, size in sizes.items():
        chunks = aside.values.pop(scope, [[], []])
        lengths = [c.numel() for c in chunks[0]]
        values = [torch.cat(c) if c else torch.zeros(0) for c in chunks]
        del chunks  # the concatenated copies replace the chunks
        exact[scope] = []
        for t in range(2):
            sure = _sure_above(counts, aside.group_scope, t, scope, len(percents))
            found = _thresholds(values[t], sure, brackets[t].lo[scope], brackets[t].hi[scope], size, percents, rule)
            if found is None:
                return None
            thresholds[t][scope], level = found
            exact[scope].append(level)
        if lengths:
            _add_exact(counts, values, exact[scope], aside.groups[scope], lengths, levels, groups)
    return counts, thresholds


def _add_exact(counts: _Counts, values: Sequence[torch.Tensor], exact: Sequence[torch.Tensor],
               chunk_groups: Sequence[int], lengths: Sequence[int], levels: int, groups: Sequence[str]) -> None:
    """Add the set-aside coordinates of one scope to the pair and per-group joint histograms."""
    cell = exact[0].mul_(levels).add_(exact[1])  # level a, level b
    pair = (cell * 2).add_(torch.signbit(values[0]) == torch.signbit(values[1]))
    counts.pairs[0][0] += torch.bincount(pair, minlength=levels * levels * 2).numpy()
    start = 0
    for group, run in itertools.groupby(zip(chunk_groups, lengths), key=lambda item: item[0]):
        stop = start + sum(length for _, length in run)  # consecutive chunks of one group
        counts.joint[groups[group]][0] += torch.bincount(cell[start:stop], minlength=levels * levels).numpy()
        start = stop


def _thresholds(values: torch.Tensor, sure: Sequence[int], los: Sequence[int], his: Sequence[int], size: int,
                percents: Sequence[float], rule: TieRule) -> tuple[list[float | None], torch.Tensor] | None:
    """One task and scope: per K the exact threshold, and every set-aside coordinate's level.
    ``sure``: per K, the coordinates outside every bracket above the K's bracket."""
    keys = values.view(torch.int32) & 0x7FFFFFFF
    bucket = keys >> 16
    found = torch.bincount(bucket, minlength=_BINS)
    chosen: list[int] = []
    kept_members: list[torch.Tensor] = []
    out: list[float | None] = []
    for i, percent in enumerate(percents):
        lo, hi = los[i], his[i]
        hist = torch.zeros(_BINS, dtype=torch.int64)
        hist[lo : hi + 1] = found[lo : hi + 1]
        hist[hi + 1] = above = sure[i] + int(found[hi + 1 :].sum())
        hist[lo - 1] = size - above - int(found[lo : hi + 1].sum())
        at = bucket_rank(hist, size, percent, rule)
        if at.bucket is None or not lo <= at.bucket <= hi:
            return None  # the sample misled the bracket
        members = torch.nonzero(bucket == at.bucket).reshape(-1)  # ascending: ties go by position
        key, (kept,) = resolve_bucket([keys[members]], at, rule)
        chosen.append(at.bucket)
        kept_members.append(members[kept])
        out.append(key_to_float(key, torch.int32))
    table = torch.zeros(_BINS, dtype=torch.int32)  # level of a bucket: the K whose chosen bucket is below it
    for b in chosen:
        table[b + 1 :] += 1
    level = torch.index_select(table, 0, bucket)
    for kept in kept_members:
        level[kept] += 1
    return out, level


def _sure_above(counts: _Counts, group_scope: Mapping[str, int], task: int, scope: int, num_k: int) -> list[int]:
    """Per K (index i): coordinates of the scope outside every bracket whose bucket lies above the K's
    bracket. The upper bounds fall with K, so those are the levels of at least ``num_k - i``."""
    levels = np.zeros(num_k + 1, np.int64)
    for group, (joint,) in counts.joint.items():
        if group_scope[group] == scope:
            levels += joint.reshape(num_k + 1, num_k + 1).sum(axis=1 - task)
    above = np.cumsum(levels[::-1])[::-1]  # above[l]: coordinates of level >= l
    return [int(above[num_k - i]) for i in range(num_k)]


__all__ = ["single_counts"]
