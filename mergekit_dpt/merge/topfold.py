"""The global top-K selection folded into the merge pass (engine-internal).

A global top-K% selection needs the threshold magnitude of every task before any tensor can be
trimmed; the exact streaming selection reads every input once or twice for it before the merge pass.
Folded, it costs one sampled pass (1/``STEP`` of the coordinates, at most about ``SAMPLE_MAX`` per task,
in runs of ``RUN`` entries) instead:

1. the sample gives, per task, a two-sided key bracket ``[lo, hi)`` holding the threshold key with
   high probability: ``WIDTH`` standard errors each side, the error taken from the runs' own
   variance (a ratio estimator over runs, never below the binomial one), so data whose neighbouring
   coordinates are alike gets a wider bracket, not a wrong one;
2. the merge pass trims with provisional selections (key >= hi kept, key < lo dropped: exact outside
   the bracket under every tie rule) and counts the keys >= hi; an entry where any task's key is
   inside its bracket is *held* (position, base, every task's untrimmed delta and mask) in the
   :class:`~mergekit_dpt.merge.majority.HeldSet` the folded TIES majority sign also uses;
3. after the pass the exact threshold, counts and exact-count tie quotas (by position, as
   :func:`~mergekit_dpt.select.select_scoped`) follow from the held keys (:meth:`TopKFold.resolve`),
   the held entries are merged again with the exact selections and patched into the output.

If a threshold is outside its bracket (the sample misled) or the held set outgrew ``HELD_CAP``, the
engine merges again with the exact selections (the same bytes). ``MERGEKIT_DPT_FOLD=sign`` keeps only
the folded majority sign, ``MERGEKIT_DPT_FOLD=0`` neither.
"""

from __future__ import annotations

import math
import os
import random
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from mergekit_dpt.merge.selection import CHUNK, chunk_name
from mergekit_dpt.merge.stats import TopK, keep_all, keeps_everything, task_count
from mergekit_dpt.select import (
    Selection,
    TieRule,
    exclude_ineligible,
    key_dtype,
    key_to_float,
    magnitude_keys,
    requested_rank,
    selection_from_answer,
)
from mergekit_dpt.taskvector.stores import Buffers

if TYPE_CHECKING:
    from mergekit_dpt.merge.majority import HeldSet
    from mergekit_dpt.merge.reading import InputSet

STEP = 32  # at least one coordinate in STEP is sampled ...
SAMPLE_MAX = 1 << 23  # ... and at most about this many per task (memory flat in model size)
RUN = 4096  # contiguous entries per sampled run
WIDTH = 6.0  # standard errors each side of the sampled threshold
MIN_SAMPLE = 4096  # fewer sampled coordinates of a task: no bracket (the exact path runs)
HELD_CAP = 1 << 24  # held coordinates (all tensors) past which the fold gives up


def topfold_enabled() -> bool:
    """``MERGEKIT_DPT_FOLD`` 0 or ``sign``: the exact selection passes run before the merge pass."""
    return os.environ.get("MERGEKIT_DPT_FOLD", "1") not in ("0", "sign")


@dataclass(frozen=True)
class Bracket:
    rank: int  # the queried rank (1 = largest) among the task's eligible coordinates
    k: int  # the requested count
    lo: int
    hi: int


@dataclass
class TopKFold:
    """The provisional selections of one global top-K request and what resolves them."""

    request: TopK
    kdtype: torch.dtype
    n_scope: int
    sizes: dict[int, int]
    fixed: dict[int, Selection]  # tasks decided without a threshold (keep all, keep none)
    brackets: dict[int, Bracket]
    above: dict[int, int] = field(default_factory=dict)  # keys >= hi seen by the merge pass
    _buffers: Buffers = field(default_factory=Buffers)

    @property
    def provisional(self) -> list[Selection]:
        """Selections that keep key >= hi (exact outside every bracket; the held entries are redone)."""
        out = []
        for t in range(len(self.sizes)):
            if t in self.fixed:
                out.append(self.fixed[t])
                continue
            hi, k = self.brackets[t].hi, self.brackets[t].k
            out.append(Selection(TieRule.EXACT_GE, self.sizes[t], k, k, hi, key_to_float(hi, self.kdtype), False,
                                 self.kdtype, {}))
        return out

    def hold(self, deltas: list[torch.Tensor], masks: list[torch.Tensor | None]) -> torch.Tensor | None:
        """Counts keys >= hi of one piece; the bool mask of entries some task's bracket holds (or None)."""
        held: torch.Tensor | None = None
        for t, br in self.brackets.items():
            n = deltas[t].numel()
            if masks[t] is None and deltas[t].dtype == torch.float32 and self.kdtype == torch.int32:
                inside = self._inside_np(t, deltas[t], br)  # NumPy's compares: ~2x torch's bool ops here
                held = inside.clone() if held is None else held.logical_or_(inside)
                continue
            keys = magnitude_keys(deltas[t], self.kdtype, out=self._buffers.get("keys", n, self.kdtype))
            if masks[t] is not None:
                exclude_ineligible(keys, masks[t])  # type: ignore[arg-type]
            ge_hi = torch.ge(keys, br.hi, out=self._buffers.get("hi", n, torch.bool))
            self.above[t] = self.above.get(t, 0) + int(torch.count_nonzero(ge_hi))
            inside = torch.ge(keys, br.lo, out=self._buffers.get("in", n, torch.bool)).logical_xor_(ge_hi)
            held = inside.clone() if held is None else held.logical_or_(inside)
        return held

    def _inside_np(self, t: int, delta: torch.Tensor, br: Bracket) -> torch.Tensor:
        """:meth:`hold` for one float32 task without a mask: the same keys and counts, in NumPy."""
        n = delta.numel()
        keys = self._buffers.get("keys", n, torch.int32).numpy()
        ge_hi = self._buffers.get("hi", n, torch.bool).numpy()
        inside = self._buffers.get("in", n, torch.bool)
        np.bitwise_and(delta.reshape(-1).numpy().view(np.int32), 0x7FFF_FFFF, out=keys)
        np.greater_equal(keys, br.hi, out=ge_hi)
        self.above[t] = self.above.get(t, 0) + int(np.count_nonzero(ge_hi))
        np.greater_equal(keys, br.lo, out=inside.numpy())
        np.logical_xor(inside.numpy(), ge_hi, out=inside.numpy())
        return inside

    def resolve(self, held: HeldSet, order: list[str]) -> list[Selection] | None:
        """The exact selections from the held keys; None when a threshold lies outside its bracket."""
        out = [self.fixed.get(t) for t in range(len(self.sizes))]
        rule = self.request.rule
        for t, br in self.brackets.items():
            pools, ties_at = [], []
            for key in order:
                entry = held.joined(key)
                if entry is None:
                    continue
                keys = magnitude_keys(entry.deltas[t], self.kdtype)
                if entry.eligible is not None:
                    exclude_ineligible(keys, entry.eligible[t])
                inside = (keys >= br.lo) & (keys < br.hi)
                pools.append(keys[inside])
                ties_at.append((key, entry.positions, keys))
            pool = torch.cat(pools) if pools else torch.empty(0, dtype=self.kdtype)
            above = self.above.get(t, 0)
            if not above < br.rank <= above + pool.numel():
                return None
            threshold = int(torch.kthvalue(pool, pool.numel() - (br.rank - above) + 1).values)
            per_chunk: dict[str, int] = {}
            names: list[str] = []
            for key, positions, keys in ties_at:
                chunks, counts = torch.unique(positions[keys == threshold] // CHUNK, return_counts=True)
                for c, count in zip(chunks.tolist(), counts.tolist()):
                    names.append(chunk_name(t, key, c))
                    per_chunk[names[-1]] = count
            out[t] = selection_from_answer(rule, self.sizes[t], br.k, self.kdtype, threshold,
                                           above + int((pool > threshold).sum()), int((pool == threshold).sum()),
                                           per_chunk, names)
        return [s for s in out if s is not None]


def plan_fold(request: TopK, inputs: InputSet) -> TopKFold | None:
    """The brackets of every task from one sampled pass, or None (the exact passes then run)."""
    if not inputs.keys:
        return None
    kdtype = key_dtype(inputs.compute_dtype(k) for k in inputs.keys)
    n_scope = sum(inputs.numel(k) for k in inputs.keys)
    sizes = {t: _eligible(inputs, t) if inputs.has_masks else n_scope for t in range(inputs.num_tasks)}
    fixed: dict[int, Selection] = {}
    ranks: dict[int, tuple[int, int]] = {}
    rule = request.rule
    for t in range(inputs.num_tasks):
        if keeps_everything(request, t) and not inputs.has_masks:
            fixed[t] = keep_all(rule, sizes[t])
            continue
        k = task_count(n_scope, request.percent[t], sizes[t], request.min_keep)
        rank = requested_rank(k, sizes[t], rule)
        if rank is None:
            everything = rule is TieRule.TIES_REFERENCE and sizes[t] > 0 and k >= sizes[t]
            fixed[t] = Selection(rule, sizes[t], k, sizes[t] if everything else 0, None, None, everything, kdtype, {})
        else:
            ranks[t] = rank, k
    brackets: dict[int, Bracket] = {}
    held = 0.0
    for t, (rank, k) in sorted(ranks.items()):  # one task's sample in memory at a time
        samples = _sample(inputs, [t], kdtype)
        found = None if samples is None else _bracket(*samples[t], rank / sizes[t], kdtype)
        if samples is None or found is None:
            return None
        brackets[t] = Bracket(rank, k, *found)
        held += _share(samples[t], brackets[t]) * sizes[t]
    if held > HELD_CAP / 2:
        return None  # the held set would be too large
    return TopKFold(request, kdtype, n_scope, sizes, fixed, brackets)


def _eligible(inputs: InputSet, t: int) -> int:
    total = 0
    for key in inputs.keys:
        mask = inputs.read_mask(t, key)
        total += inputs.numel(key) if mask is None else int(torch.count_nonzero(mask))
    return total


def sample_step(n_scope: int) -> int:
    """One coordinate in this many is sampled: ``STEP``, or more past ``SAMPLE_MAX * STEP`` coordinates."""
    return max(STEP, -(-n_scope // SAMPLE_MAX))


def _ranges(key: str, n: int, step: int) -> list[tuple[int, int]]:
    """Runs of ``RUN`` entries, one per window of ``RUN * step`` at a seeded offset (a smaller
    tensor, or the last part of one, is sampled with the probability of its size)."""
    span = RUN * step
    rng = random.Random(f"topfold/{key}")
    out = []
    for start in range(0, n, span):
        stop = min(start + span, n)
        run = min(RUN, stop - start)
        offset = start + rng.randrange(stop - start - run + 1)
        if stop - start >= span or rng.random() < (stop - start) / span:
            out.append((offset, offset + run))
    return out


def _sample(inputs: InputSet, tasks: list[int],
            kdtype: torch.dtype) -> dict[int, tuple[torch.Tensor, torch.Tensor]] | None:
    """Per task: the sampled eligible keys and the run each came from."""
    keys: dict[int, list[torch.Tensor]] = {t: [] for t in tasks}
    runs: dict[int, list[torch.Tensor]] = {t: [] for t in tasks}
    counter = 0
    step = sample_step(sum(inputs.numel(k) for k in inputs.keys))
    for key in inputs.keys:
        ranges = _ranges(key, inputs.numel(key), step)
        if not ranges:
            continue
        lengths = torch.tensor([b - a for a, b in ranges])
        ids = torch.repeat_interleave(torch.arange(counter, counter + len(ranges), dtype=torch.int32), lengths)
        counter += len(ranges)
        for t in tasks:
            values = inputs.sample_delta(t, key, ranges)
            if values is None:
                return None
            sampled = magnitude_keys(values, kdtype)
            mask = inputs.read_mask(t, key)
            if mask is not None:
                keep = torch.cat([mask[a:b] for a, b in ranges])
                keys[t].append(sampled[keep])
                runs[t].append(ids[keep])
            else:
                keys[t].append(sampled)
                runs[t].append(ids)
    return {t: (torch.cat(keys[t]), torch.cat(runs[t])) if keys[t] else
            (torch.empty(0, dtype=kdtype), torch.empty(0, dtype=torch.int32)) for t in tasks}


def _at_rank(ordered: Any, j: int) -> int:
    """The j-th largest (1-based) of keys sorted ascending (a NumPy array)."""
    return int(ordered[ordered.shape[0] - j])


def _bracket(keys: torch.Tensor, runs: torch.Tensor, p: float, kdtype: torch.dtype) -> tuple[int, int] | None:
    """(lo, hi) around the sampled key at fraction ``p`` from the top, or None."""
    m = keys.numel()
    if m < MIN_SAMPLE:
        return None
    ordered = np.sort(keys.numpy())  # one sort (SIMD) answers the three ranks below
    center = _at_rank(ordered, min(m, max(1, math.ceil(p * m))))
    size = torch.bincount(runs.long()).double()
    hits = torch.bincount(runs[keys >= center].long(), minlength=size.numel()).double()
    blocks = int((size > 0).sum())
    frac = float(hits.sum()) / m
    spread = float(((hits - frac * size) ** 2).sum()) * blocks / max(1, blocks - 1)
    error = max(math.sqrt(spread) / m, math.sqrt(max(p * (1 - p), 1.0 / m) / m))
    width = WIDTH * error + 2.0 / m
    j_hi, j_lo = math.floor(m * (p - width)), math.ceil(m * (p + width))
    if j_hi < 1 or j_lo > m:
        return None
    hi, lo = _at_rank(ordered, j_hi), _at_rank(ordered, j_lo)
    if lo <= 0:
        return None
    return lo, max(hi, lo + 1)


def _share(sample: tuple[torch.Tensor, torch.Tensor], br: Bracket) -> float:
    keys = sample[0]
    return float(((keys >= br.lo) & (keys < br.hi)).sum()) / max(1, keys.numel())
