"""The one-read analysis of two task vectors: a sampled bracket, then one pass that counts everything.

A small strided sample of each task (1/32 of the coordinates, in runs) estimates, per scope and K,
the range of top-16-bit key buckets that must hold the exact threshold (a bracket several standard
errors wide). One lookup table per task and scope maps the top 16 bits of a float32 (sign bit
included) straight to a code: the coordinate's level (how many nested K masks hold it surely) and
sign, or "inside some bracket" (also every Inf and NaN). Every piece is then read once: two table
lookups and one add give a joint index whose histogram holds every count of the coordinates outside
all brackets; those inside one (a few percent) are kept aside, and checked to be finite. After the
pass the bracket members and the counts above each bracket give the exact top-bits histogram around
every threshold, :func:`~mergekit_dpt.select.bucket_rank` places it, a histogram of the members' low
16 bits finds the exact key (the answer of :func:`~mergekit_dpt.select.resolve_bucket`, ties by
position as everywhere), and the set-aside coordinates are counted with their exact levels. The
results are those of :func:`~mergekit_dpt.analysis.fused.fused_counts`; when a threshold falls outside
its bracket (data the sample misrepresents) or the case is not covered (float64, other than two
tasks, signs that must tell -0.0 apart), :func:`single_counts` returns None and the caller uses the
two-pass path.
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
from mergekit_dpt.checks import check_finite
from mergekit_dpt.select import (
    RADIX_BITS,
    BucketRank,
    TieRule,
    bucket_rank,
    keep_count,
    key_to_float,
)
from mergekit_dpt.taskvector.source import VectorSource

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
    """The coordinates inside some bracket, in position order: per task one buffer of ASIDE_LIMIT values
    (its pages are touched only as it fills), per piece its scope, group and extent in the buffers."""

    buffers: list[torch.Tensor] = field(default_factory=lambda: [torch.empty(ASIDE_LIMIT) for _ in range(2)])
    parts: list[tuple[int, int, int, int]] = field(default_factory=list)  # scope, group index, start, stop
    group_scope: dict[str, int] = field(default_factory=dict)
    size: int = 0

    def add(self, scope: int, group: int, values: Sequence[torch.Tensor],
            where: torch.Tensor) -> list[torch.Tensor] | None:
        """The set-aside values of both tasks (views into the buffers), or None when they would overflow."""
        start, stop = self.size, self.size + where.numel()
        if stop > ASIDE_LIMIT:
            return None
        kept = [torch.index_select(v, 0, where, out=buf[start:stop]) for v, buf in zip(values, self.buffers)]
        self.parts.append((scope, group, start, stop))
        self.size = stop
        return kept

    def of_scope(self, scope: int) -> tuple[list[torch.Tensor], list[int], list[int]]:
        """Per task the scope's values (no copy when it is the only scope), per part its group and length."""
        parts = [part for part in self.parts if part[0] == scope]
        if len(parts) == len(self.parts) or not parts:  # the only scope, or none of the values
            values = [buf[: self.size if parts else 0] for buf in self.buffers]
        else:
            values = [torch.cat([buf[start:stop] for _, _, start, stop in parts]) for buf in self.buffers]
        return values, [part[1] for part in parts], [part[3] - part[2] for part in parts]


def single_counts(sources: Sequence[ChunkedSource], names: Sequence[str], group_of: Mapping[str, str],
                  scope_of: Mapping[str, int], sizes: Mapping[int, int], percents: Sequence[float],
                  rule: TieRule, progress: Progress | None, zeros_active: bool, finite: bool,
                  samplers: Sequence[VectorSource]) -> tuple[_Counts, list[dict[int, list[float | None]]]] | None:
    """Counts and exact thresholds from one read of every piece, or None (use the two-pass path).

    ``sources`` and ``samplers`` (the same inputs, read piece by piece and sampled) need not check that
    the values are finite: with ``finite`` the pass does (a NaN or Inf falls in no level: its code puts
    it aside, and the set-aside values of every piece are checked), raising the sources' own error."""
    if len(sources) != 2 or zeros_active or not finite or sys.byteorder != "little":
        return None
    if any(s.dtype(n) != torch.float32 or s.source.device.type != "cpu" for s in sources for n in names):
        return None
    if min(sizes.values()) < MIN_COORDINATES:
        return None
    if 8 * (len(percents) + 1) ** 2 >= 1 << 15:
        return None  # joint indices beyond int16: too many K for one table (the two-pass path takes them)
    brackets = []
    for src, sampler in zip(sources, samplers, strict=True):
        found = _brackets(src, sampler, scope_of, sizes, percents, rule)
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
    runs: list[np.ndarray] = field(default_factory=list)  # buckets of one run in VARIANCE_EVERY


def _sample(source: ChunkedSource, vector: VectorSource, scope_of: Mapping[str, int]) -> dict[int, _Sample]:
    """Per scope: runs of SAMPLE_RUN entries, one every SAMPLE_RUN * SAMPLE_EVERY of each tensor.

    One read per run, then the top bits and one histogram per tensor in numpy (a torch op on a whole
    tensor's runs would wake the thread pool for a few microseconds of work)."""
    out: dict[int, _Sample] = {}
    scope_by_name = {p.name: scope_of[p.label] for p in source.pieces}
    for name in vector.names():
        n = vector.numel(name)
        runs = max(1, n // (SAMPLE_RUN * SAMPLE_EVERY))
        got = [vector.read_range(name, start, min(start + SAMPLE_RUN, n)).reshape(-1)
               for start in ((j * n) // runs for j in range(runs))]
        buckets = (np.concatenate([g.numpy() for g in got]).view(np.int32) >> 16) & 0x7FFF  # numpy: no thread pool
        scope = scope_by_name[name]
        if scope not in out:
            out[scope] = _Sample(np.zeros(_BINS), 0)
        sample = out[scope]
        sample.estimate += np.bincount(buckets, minlength=_BINS) * (n / buckets.size)
        sample.samples += buckets.size
        offsets = np.cumsum([0] + [g.numel() for g in got])
        sample.runs.extend(buckets[offsets[j] : offsets[j + 1]].copy() for j in range(0, runs, VARIANCE_EVERY))
    return out


def _brackets(source: ChunkedSource, sampler: VectorSource, scope_of: Mapping[str, int], sizes: Mapping[int, int],
              percents: Sequence[float], rule: TieRule) -> _Brackets | None:
    """The bracket of every (scope, K) from the sample; None when one would reach the zeros' bucket."""
    lo: dict[int, list[int]] = {}
    hi: dict[int, list[int]] = {}
    for scope, sample in _sample(source, sampler, scope_of).items():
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


def _design_effect(runs: Sequence[np.ndarray], bucket: int) -> float:
    """How much more the share above ``bucket`` varies between runs than between independent draws
    (at least 1): the runs are contiguous, so neighbouring coordinates alike widen the bracket."""
    lengths = np.array([r.size for r in runs], dtype=np.float64)
    starts = np.concatenate([[0], np.cumsum(lengths[:-1])]).astype(np.int64)
    counts = np.add.reduceat((np.concatenate(runs) >= bucket).astype(np.int64), starts).astype(np.float64)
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
    """Codes of every 16-bit pattern (sign bit on top) for task 0 or 1; inside a bracket: ``certain``.
    (numpy: a torch op on 65536 entries would wake the thread pool.)"""
    levels = num_k + 1
    certain = levels * levels * 4  # joint indices of coordinates outside every bracket are below this
    pattern = np.arange(_BINS, dtype=np.int64)
    bucket, negative = pattern & 0x7FFF, pattern >> 15
    level = np.zeros(_BINS, dtype=np.int64)
    inside = (bucket & 0x7F80) == 0x7F80  # all exponent bits set: Inf or NaN, set aside and checked
    for low, high in zip(lo, hi):
        level += bucket > high
        inside |= (bucket >= low) & (bucket <= high)
    code = level * (levels * 4) + negative * 2 if task == 0 else level * 4 + negative
    code[inside] = certain
    return torch.from_numpy(code.astype(np.uint8 if 2 * certain < 256 else np.int16))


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
                kept = aside.add(scope, group_index[group], values, where)
                if kept is None:
                    return None  # too many set aside (data the sample misrepresents): the two-pass path
                _check_finite(kept, sources, name)
            for pair, dot in zip(pairs, dots.result()):
                tally.add(counts.dots, pair, dot)
            if progress is not None:
                progress("count", index + 1, len(names))
    for group, hist in hists.items():
        grid = hist.reshape(levels, levels, 2, 2).numpy()  # level a, level b, sign a, sign b
        counts.joint[group] = [grid.sum((2, 3)).reshape(-1).astype(np.int64)]
        same = np.stack([grid[:, :, 0, 1] + grid[:, :, 1, 0], grid[:, :, 0, 0] + grid[:, :, 1, 1]], axis=-1)
        counts.pairs[0][0] += same.reshape(-1)
    return counts, aside, groups


def _check_finite(kept: Sequence[torch.Tensor], sources: Sequence[ChunkedSource], label: str) -> None:
    """The sources' NonFiniteError when a set-aside value (every Inf and NaN is one) is not finite."""
    for values, src in zip(kept, sources):
        if not np.isfinite(values.numpy()).all():  # numpy: a torch op this size would wake the thread pool
            name = src.piece(label).name
            check_finite(name, src.source.vector[name], src.label)  # the message counts the whole tensor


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
    """Exact thresholds from the bracket members (the second task on a second thread, each op on one
    torch thread); the set-aside coordinates counted exactly."""
    levels = len(percents) + 1
    thresholds: list[dict[int, list[float | None]]] = [{}, {}]
    with ThreadPoolExecutor(1, "analysis-finish") as pool:
        for scope, size in sizes.items():
            values, part_groups, lengths = aside.of_scope(scope)
            sure = [_sure_above(counts, aside.group_scope, t, scope, len(percents)) for t in range(2)]
            second = pool.submit(_thresholds, values[1], sure[1], brackets[1].lo[scope], brackets[1].hi[scope],
                                 size, percents, rule)
            found = [_thresholds(values[0], sure[0], brackets[0].lo[scope], brackets[0].hi[scope], size, percents,
                                 rule), second.result()]
            exact: list[np.ndarray] = []
            for t, got in enumerate(found):
                if got is None:
                    return None
                thresholds[t][scope], level = got
                exact.append(level)
            if lengths:
                _add_exact(counts, values, exact, part_groups, lengths, levels, groups)
    return counts, thresholds


def _add_exact(counts: _Counts, values: Sequence[torch.Tensor], exact: Sequence[np.ndarray],
               chunk_groups: Sequence[int], lengths: Sequence[int], levels: int, groups: Sequence[str]) -> None:
    """Add the set-aside coordinates of one scope to the pair and per-group joint histograms (numpy
    elementwise, torch histograms: the fastest of each on one thread)."""
    cell = exact[0].astype(np.uint8 if 2 * levels * levels <= 256 else np.int16)
    cell *= levels
    cell += exact[1]  # level a, level b
    same = np.bitwise_xor(values[0].numpy().view(np.int32), values[1].numpy().view(np.int32)) >= 0  # sign bits
    pair = cell * 2
    pair += same
    counts.pairs[0][0] += torch.bincount(torch.from_numpy(pair), minlength=levels * levels * 2).numpy()
    cells = torch.from_numpy(cell)
    start = 0
    for group, run in itertools.groupby(zip(chunk_groups, lengths), key=lambda item: item[0]):
        stop = start + sum(length for _, length in run)  # consecutive chunks of one group
        counts.joint[groups[group]][0] += torch.bincount(cells[start:stop], minlength=levels * levels).numpy()
        start = stop


def _thresholds(values: torch.Tensor, sure: Sequence[int], los: Sequence[int], his: Sequence[int], size: int,
                percents: Sequence[float], rule: TieRule) -> tuple[list[float | None], np.ndarray] | None:
    """One task and scope: per K the exact threshold, and every set-aside coordinate's level (uint8).
    ``sure``: per K, the coordinates outside every bracket above the K's bracket. Only 16-bit buckets
    and the members' keys are made (the two tasks run at once: little memory each)."""
    bits = values.numpy().view(np.int32)
    bucket = values.numpy().view(np.int16)[1::2] & 0x7FFF  # little-endian: the high half, sign bit cleared
    found = torch.bincount(torch.from_numpy(bucket), minlength=_BINS)
    chosen: list[int] = []
    kept_members: list[np.ndarray] = []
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
        members = np.flatnonzero(bucket == at.bucket)  # ascending: ties go by position
        key, kept = _resolve(torch.from_numpy(bits[members] & 0x7FFFFFFF), at, rule)
        chosen.append(at.bucket)
        kept_members.append(members[kept.numpy()])
        out.append(key_to_float(key, torch.int32))
    level = np.zeros(bucket.shape, dtype=np.uint8)  # the K whose chosen bucket is below the coordinate's
    for b in chosen:
        level += (bucket > b).view(np.uint8)
    for positions in kept_members:
        level[positions] += 1
    return out, level


def _resolve(members: torch.Tensor, at: BucketRank, rule: TieRule) -> tuple[int, torch.Tensor]:
    """:func:`~mergekit_dpt.select.resolve_bucket` for float32 keys of one top-16-bit bucket, the
    threshold key found from a histogram of the low 16 bits (no sort): the same key, the same kept mask."""
    assert at.bucket is not None
    counts = torch.bincount(members & 0xFFFF, minlength=1 << 16).flip(0).cumsum(0)  # [j]: low bits >= 65535 - j
    j = int(torch.searchsorted(counts, torch.tensor([at.within], dtype=counts.dtype))[0])  # within-th largest
    key = (at.bucket << 16) | (0xFFFF - j)
    keep = members >= key if rule in (TieRule.EXACT_GE, TieRule.TIES_REFERENCE) else members > key
    ties_left = at.k - at.above - (int(counts[j - 1]) if j else 0)
    if rule is TieRule.EXACT_COUNT and ties_left > 0:
        keep[torch.nonzero(members == key).reshape(-1)[:ties_left]] = True
    return key, keep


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
