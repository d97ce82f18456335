"""Activation masks M_t^(K), Overlap(K) and the per-group Plan-only / Pred-only / Conflict / Not-activated
counts, accumulated tensor by tensor.

For each task and K the exact top-K% selection (:mod:`mergekit_dpt.select`) gives a threshold; a
counting pass then reads every tensor of every task once. Masks at growing K are nested, so each
coordinate gets a *level* per task (how many of the K's masks hold it) and one ``bincount`` of the
joint levels per tensor yields every count at every K at once: per task, conflict, union, and, from
the pairwise level histograms with a sign bit, intersections and sign agreement.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from mergekit_dpt.analysis.report import GroupCounts, KResult, PairCounts
from mergekit_dpt.devices import DeviceBuffers, is_cpu
from mergekit_dpt.errors import ParameterError
from mergekit_dpt.select import (
    MappingSource,
    Selection,
    TensorSource,
    TieRule,
    keep_count,
    key_dtype,
    magnitude_keys,
    select_ranks,
    select_scoped,
)

SCOPES = ("global", "group", "tensor")
_MAX_JOINT_BINS = 1 << 20
MAX_TASKS = _MAX_JOINT_BINS.bit_length() - 1  # one K at a time: 2 ** tasks joint bins

Progress = Callable[[str, int, int], None]  # (stage, done, total)


@dataclass
class _Counts:
    """Histograms accumulated over the tensors (per group: joint levels; overall: pairs)."""

    joint: dict[str, list[np.ndarray]]  # group -> per K-chunk flat joint-level histogram
    pairs: list[np.ndarray]  # per K-chunk: (pairs, B*B*2) histogram
    sizes: dict[str, int]
    dots: np.ndarray  # task x task sums of products (float64)


def k_chunks(num_k: int, num_tasks: int) -> list[range]:
    """Split the K list so that each chunk's joint histogram (levels + 1) ** tasks stays small."""
    size = num_k
    while size > 1 and (size + 1) ** num_tasks > _MAX_JOINT_BINS:
        size -= 1
    if (size + 1) ** num_tasks > _MAX_JOINT_BINS:
        raise ParameterError(f"{num_tasks} task vectors are too many to analyse jointly (at most {MAX_TASKS}); "
                             "analyse them in smaller sets")
    return [range(i, min(i + size, num_k)) for i in range(0, num_k, size)]


def thresholds_for(
    sources: Sequence[TensorSource],
    percents: Sequence[float],
    scope: str,
    scope_of: Mapping[str, int],
    sizes: Mapping[int, int],
    rule: TieRule,
) -> list[list[dict[int, Selection]]] | None:
    """selections[task][k_index][scope_id], or None for the per-tensor scope (done inline)."""
    if scope == "tensor":
        return None
    requests = [(s, keep_count(sizes[s], p)) for p in percents for s in sorted(sizes)]
    out = []
    for src in sources:
        flat = select_scoped(src, requests, rule, scope_of)
        per_k: list[dict[int, Selection]] = []
        for i in range(len(percents)):
            chunk = flat[i * len(sizes) : (i + 1) * len(sizes)]
            per_k.append({s: sel for (s, _), sel in zip(requests[i * len(sizes) :], chunk)})
        out.append(per_k)
    return out


_Work = DeviceBuffers  # per-task scratch buffers reused across tensors (on the device of the values)


class Tally:
    """Adds per-tensor histograms and dot products into the numpy counts.

    A CPU tensor is added at once (today's arithmetic); a device tensor is summed on its device
    (integers: exact; dot products: in float64, as the CPU path adds them) and brought to the CPU
    once, by :meth:`flush`, so a pass makes no host sync per histogram.
    """

    def __init__(self) -> None:
        self._pending: dict[tuple[int, Any], tuple[np.ndarray, Any, torch.Tensor]] = {}

    def add(self, array: np.ndarray, index: Any, value: torch.Tensor) -> None:
        """``array[index] += value``, now (CPU) or at :meth:`flush` (another device)."""
        if is_cpu(value.device):
            array[index] += float(value) if value.is_floating_point() else value.numpy()
            return
        key = (id(array), index)
        if key in self._pending:
            self._pending[key][2].add_(value)
        else:
            wide = value.to(torch.float64 if value.is_floating_point() else torch.int64, copy=True)
            self._pending[key] = (array, index, wide)

    def flush(self) -> None:
        for array, index, value in self._pending.values():
            array[index] += value.cpu().numpy()
        self._pending.clear()


def count_masks(
    sources: Sequence[TensorSource],
    names: Sequence[str],
    group_of: Mapping[str, str],
    scope_of: Mapping[str, int],
    percents: Sequence[float],
    selections: list[list[dict[int, Selection]]] | None,
    rule: TieRule,
    progress: Progress | None = None,
    zeros_active: bool = False,
) -> _Counts:
    """The counting pass: one read of every tensor of every task."""
    num_tasks, num_k = len(sources), len(percents)
    chunks = k_chunks(num_k, num_tasks)
    pairs = list(itertools.combinations(range(num_tasks), 2))
    counts = _Counts({}, [np.zeros((len(pairs), (len(c) + 1) ** 2 * 2), np.int64) for c in chunks], {},
                     np.zeros((num_tasks, num_tasks)))
    work, tally = _Work(), Tally()
    for index, name in enumerate(names):
        values = [src.values(name).reshape(-1) for src in sources]
        n = values[0].numel()
        work.device = values[0].device
        kdtype = key_dtype(v.dtype for v in values)
        keys = [magnitude_keys(v, kdtype, out=work.get(f"keys{t}", n, kdtype)) for t, v in enumerate(values)]
        sels = _selections_of(name, values, selections, scope_of, percents, rule)
        group = group_of[name]
        counts.sizes[group] = counts.sizes.get(group, 0) + n
        joint = counts.joint.setdefault(group, [np.zeros((len(c) + 1) ** num_tasks, np.int64) for c in chunks])
        negative = [torch.lt(v, 0, out=work.get(f"neg{t}", n, torch.bool)) for t, v in enumerate(values)]
        for c, chunk in enumerate(chunks):
            base = len(chunk) + 1
            levels = [_levels(name, keys[t], [sels[t][i] for i in chunk], work, t, zeros_active)
                      for t in range(num_tasks)]
            for p, (a, b) in enumerate(pairs):
                same = torch.eq(negative[a], negative[b], out=work.get("same", n, torch.bool))
                hist = _pair_hist(levels[a], levels[b], same, base, work)
                tally.add(counts.pairs[c], p, hist)
                if num_tasks == 2:
                    tally.add(joint[c], (), hist.reshape(base * base, 2).sum(1))
            if num_tasks > 2:
                tally.add(joint[c], (), _joint_hist(levels, base))
        for a in range(num_tasks):
            for b in range(a, num_tasks):
                tally.add(counts.dots, (a, b), torch.dot(values[a], values[b]))
        if progress is not None:
            progress("count", index + 1, len(names))
    tally.flush()
    return counts


def _selections_of(
    name: str,
    values: Sequence[torch.Tensor],
    selections: list[list[dict[int, Selection]]] | None,
    scope_of: Mapping[str, int],
    percents: Sequence[float],
    rule: TieRule,
) -> list[list[Selection]]:
    if selections is not None:
        return [[per_k[i][scope_of[name]] for i in range(len(percents))] for per_k in selections]
    n = values[0].numel()
    counts = [keep_count(n, p) for p in percents]
    return [select_ranks(MappingSource({name: v}), counts, rule) for v in values]


def _levels(name: str, keys: torch.Tensor, sels: Sequence[Selection], work: _Work, task: int,
            zeros_active: bool = False) -> torch.Tensor:
    """How many of the (nested) masks hold each coordinate, as uint8.

    Unless ``zeros_active``, a coordinate the task left at exactly zero is never active, even when the
    top-K% reaches below the task's non-zero coordinates (then the mask is every non-zero one).
    """
    n = keys.numel()
    level = work.get(f"level{task}", n, torch.uint8).zero_()
    mask = work.get("mask", n, torch.bool)
    for sel in sels:
        got = sel.mask_keys(name, keys, out=mask)
        if not zeros_active and (sel.keep_all or sel.threshold_key == 0):
            got &= keys > 0
        level += got
    return level


def _joint_hist(levels: Sequence[torch.Tensor], base: int) -> torch.Tensor:
    index = torch.zeros(levels[0].shape, dtype=torch.int64, device=levels[0].device)
    for level in levels:  # task 0 is the most significant digit, so a C-order reshape gives axis t = task t
        index *= base
        index += level
    return torch.bincount(index, minlength=base ** len(levels))


def _pair_hist(a: torch.Tensor, b: torch.Tensor, same_sign: torch.Tensor, base: int, work: _Work) -> torch.Tensor:
    """Histogram of (level_a, level_b, same sign) in uint8 arithmetic when it fits (base <= 11)."""
    dtype = torch.uint8 if base * base * 2 <= 256 else torch.int64
    index = work.get("pair", a.numel(), dtype)
    torch.mul(a.to(dtype) if dtype != torch.uint8 else a, base, out=index)
    index += b
    index *= 2
    index += same_sign
    return torch.bincount(index, minlength=base * base * 2)


def group_counts(
    joint: np.ndarray, num_tasks: int, local_k: int, chunk_len: int, tasks: Sequence[str], name: str, size: int
) -> GroupCounts:
    """The four categories at the ``local_k``-th K of a chunk, from a joint level histogram."""
    hist = joint.reshape((chunk_len + 1,) * num_tasks)
    need = chunk_len - local_k  # level a coordinate needs to be in this K's mask
    grids = np.meshgrid(*[np.arange(chunk_len + 1)] * num_tasks, indexing="ij")
    active = [g >= need for g in grids]
    n_active = sum(a.astype(np.int64) for a in active)
    only = {tasks[t]: int(hist[active[t] & (n_active == 1)].sum()) for t in range(num_tasks)}
    conflict = int(hist[n_active >= 2].sum())
    inactive = int(hist[n_active == 0].sum())
    return GroupCounts(name, size, only, conflict, inactive)


def pair_counts(hist: np.ndarray, local_k: int, chunk_len: int, a: str, b: str) -> PairCounts:
    grid = hist.reshape(chunk_len + 1, chunk_len + 1, 2)
    need = chunk_len - local_k
    in_a = int(grid[need:, :, :].sum())
    in_b = int(grid[:, need:, :].sum())
    inter = int(grid[need:, need:, :].sum())
    same = int(grid[need:, need:, 1].sum())
    return PairCounts(a, b, inter, in_a + in_b - inter, same)


def selection_thresholds(selections: list[list[dict[int, Selection]]] | None) -> list[dict[int, list[float | None]]]:
    """thresholds[task][scope][k_index] from selections (empty for the per-tensor scope)."""
    if selections is None:
        return []
    out = []
    for per_k in selections:
        scopes = sorted(per_k[0]) if per_k else []
        out.append({s: [per_k[i][s].threshold for i in range(len(per_k))] for s in scopes})
    return out


def build_results(
    counts: _Counts,
    tasks: Sequence[str],
    percents: Sequence[float],
    group_order: Sequence[str],
    thresholds: list[dict[int, list[float | None]]],
    scope: str,
) -> list[KResult]:
    num_tasks = len(tasks)
    chunks = k_chunks(len(percents), num_tasks)
    pairs = list(itertools.combinations(range(num_tasks), 2))
    results = []
    for c, chunk in enumerate(chunks):
        for local, i in enumerate(chunk):
            groups = [
                group_counts(counts.joint[g][c], num_tasks, local, len(chunk), tasks, g, counts.sizes[g])
                for g in group_order
                if g in counts.joint
            ]
            conflict = sum(g.conflict for g in groups)
            union = sum(g.union for g in groups)
            pair_list = [pair_counts(counts.pairs[c][p], local, len(chunk), tasks[a], tasks[b])
                         for p, (a, b) in enumerate(pairs)]
            active = _active_counts(counts, c, local, len(chunk), tasks)
            shown = {
                tasks[t]: (thresholds[t][0][i] if thresholds and scope == "global" else None)
                for t in range(num_tasks)
            }
            results.append(KResult(float(percents[i]), active, conflict, union, groups, pair_list, shown))
    return results


def _active_counts(counts: _Counts, chunk: int, local: int, chunk_len: int, tasks: Sequence[str]) -> dict[str, int]:
    num_tasks = len(tasks)
    need = chunk_len - local
    out = dict.fromkeys(tasks, 0)
    for joint in counts.joint.values():
        hist = joint[chunk].reshape((chunk_len + 1,) * num_tasks)
        for t, task in enumerate(tasks):
            index = [slice(None)] * num_tasks
            index[t] = slice(need, None)
            out[task] += int(hist[tuple(index)].sum())
    return out


def cosine_matrix(dots: np.ndarray) -> tuple[list[list[float | None]], list[float]]:
    n = dots.shape[0]
    norms = [math.sqrt(max(float(dots[i, i]), 0.0)) for i in range(n)]
    cos: list[list[float | None]] = [[None] * n for _ in range(n)]
    for a in range(n):
        for b in range(n):
            d = dots[min(a, b), max(a, b)]
            cos[a][b] = float(d / (norms[a] * norms[b])) if norms[a] and norms[b] else None
    return cos, norms
