"""Statistics folded into the merge pass, and how the held entries are finished (engine-internal).

Two statistics can be folded (see :mod:`.majority` and :mod:`.topfold`): the TIES majority sign and
the global top-K thresholds. Both hold entries in one :class:`~.majority.HeldSet`; after the pass
:meth:`Folds.finish` resolves the exact selections, corrects the majority sum for the entries the
top-K fold held (their provisional trim voted), sets the sign, and merges every held entry again with
the method's own ``combine`` (elementwise: the same bits as a whole-tensor merge), chunk by chunk so
exact-count tie quotas apply as in the merge pass. When the top-K fold fails (a threshold outside its
bracket, or too many held entries) every merged tensor is merged again with the exact selections and
written over the provisional output (the same bytes as the exact path; never a wrong output).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import torch

from mergekit_dpt.checks import all_finite
from mergekit_dpt.devices import is_cpu
from mergekit_dpt.merge import steps
from mergekit_dpt.merge.majority import Entries, HeldSet, MajorityFold, fold_enabled
from mergekit_dpt.merge.passdata import Read
from mergekit_dpt.merge.plan import MergePlan
from mergekit_dpt.merge.selection import CHUNK, shrink_to_selection
from mergekit_dpt.merge.stats import MAJORITY
from mergekit_dpt.merge.topfold import HELD_CAP, TopKFold, topfold_enabled
from mergekit_dpt.select import Selection

Patch = tuple[str, torch.Tensor, torch.Tensor]  # (tensor name, flat positions, values in the output dtype)


def can_fold_sign(plan: MergePlan) -> bool:
    """Whether the merge pass itself can collect the TIES majority sign (see :mod:`.majority`)."""
    spec, request = plan.spec, plan.request()
    return (request.majority_sign and spec.sign_dependent is not None and spec.elementwise and fold_enabled()
            and plan.tensor_params is None and is_cpu(plan.device) and (request.top_k is None or request.trim))


def can_fold_topk(plan: MergePlan) -> bool:
    """Whether the merge pass can decide a global top-K selection (see :mod:`.topfold`)."""
    spec, request = plan.spec, plan.request()
    top_k = request.top_k
    return (top_k is not None and top_k.scope == "global" and spec.elementwise and spec.prepare is None
            and topfold_enabled() and plan.tensor_params is None and is_cpu(plan.device)
            and not plan.inputs.allow_nonfinite and plan.inputs.can_split()
            and (not request.majority_sign or can_fold_sign(plan)))


def can_fold(plan: MergePlan) -> bool:
    """Whether a written merge folds a statistic into its merge pass."""
    return can_fold_sign(plan) or can_fold_topk(plan)


class Folds:
    """The folded statistics of one merge pass and the entries they hold."""

    def __init__(self, merger: Any, topk: TopKFold | None) -> None:
        plan: MergePlan = merger.plan
        self.merger = merger
        self.held = HeldSet()
        self.topk = topk
        self.majority: MajorityFold | None = None
        if plan.request().majority_sign:
            dependent, params, weights = plan.spec.sign_dependent, plan.params, plan.weights
            if dependent is None:  # pragma: no cover - can_fold_sign checks it
                raise ValueError(f"method {plan.spec.name!r} cannot fold its majority sign")
            self.majority = MajorityFold(weights, lambda deltas, elected: dependent(deltas, weights, params, elected),
                                          self.held)
        self.failed = False  # the held set outgrew its cap: the merge is redone exactly
        self._current: torch.Tensor | None = None  # the top-K held entries of the piece being merged

    def before_trim(self, key: str, offset: int, base: torch.Tensor, deltas: list[torch.Tensor],
                    masks: list[torch.Tensor | None]) -> None:
        """One piece's untrimmed deltas (entries from ``offset``): hold what a bracket cannot decide."""
        self._current = None
        if self.topk is None or self.failed:
            return
        inside = self.topk.hold(deltas, masks)
        if inside is None:
            return
        index = torch.from_numpy(np.flatnonzero(inside.numpy()))  # NumPy's: several times torch's here
        self.held.add(key, index, offset, base, deltas, masks, True)
        self._current = inside
        if self.held.count > HELD_CAP:
            self.failed, self.held = True, HeldSet()
            if self.majority is not None:
                self.majority.held = self.held

    def observe(self, key: str, offset: int, sl: slice, base: torch.Tensor, deltas: list[torch.Tensor],
                masks: list[torch.Tensor | None]) -> None:
        """One chunk (``sl`` of the piece read last) as ``combine`` sees it."""
        if self.majority is not None:
            exclude = None if self._current is None else self._current[sl]
            self.majority.observe(key, offset, base, deltas, exclude, masks)

    def finish(self) -> Iterator[Patch]:
        merger, stats = self.merger, self.merger.stats
        exact: list[Selection] | None = None
        provisional: list[Selection] | None = None
        if self.topk is not None:
            order = list(merger.plan.inputs.keys)
            exact = None if self.failed else self.topk.resolve(self.held, order)
            if exact is None:
                yield from _redo(merger)
                return
            provisional = self.topk.provisional
            stats.selections[self.topk.request.label] = exact
        groups = [(key, chunk, part) for key in self.held.keys()
                  for chunk, part in _chunks(self.held.joined(key))]  # type: ignore[arg-type]
        trimmed = {}
        correction = 0.0
        for key, chunk, part in groups:
            trimmed[(key, chunk)] = _trim(part.deltas, exact, key, chunk)
            if self.majority is not None and provisional is not None and bool(part.topk.any()):
                voted = [d[part.topk] for d in _trim(part.deltas, provisional, key, chunk)]
                now = [d[part.topk] for d in trimmed[(key, chunk)]]
                correction += self._votes(now) - self._votes(voted)
        if self.majority is not None:
            stats.sums[MAJORITY] = self.majority.total + correction
        for key, chunk, part in groups:
            yield from self._merge(key, chunk, part, trimmed[(key, chunk)])

    def _votes(self, deltas: list[torch.Tensor]) -> float:
        weights = self.merger.plan.weights
        return float(steps.elect_sign(steps.weighted(deltas, weights)).sum())

    def _merge(self, key: str, chunk: int, part: Entries, deltas: list[torch.Tensor]) -> Iterator[Patch]:
        merger = self.merger
        inputs = merger.plan.inputs
        selections = merger.stats.selections.get(merger.request.top_k.label) if merger.request.top_k else None
        eligible: list[torch.Tensor | None] = list(part.eligible) if part.eligible is not None else \
            [None] * len(deltas)
        read = Read(part.base, deltas, eligible, selections, chunk)
        stats = merger._stats(key, read, 0, slice(0, part.base.numel()))
        merged = torch.add(merger._combine(key, part.base, deltas, stats), part.base)
        if not all_finite(merged):
            merger._check_finite(key, merged, [part.base, *deltas], None)
        values = merged.to(merger.plan.output_dtype(key))
        for name in (key, *sorted(a for a, c in inputs.aliases.items() if c == key)):
            yield name, part.positions, values


def _chunks(entries: Entries) -> Iterator[tuple[int, Entries]]:
    """The held entries of one tensor, chunk by chunk (``selection.CHUNK``), in position order."""
    chunks = entries.positions // CHUNK
    values, counts = torch.unique_consecutive(chunks, return_counts=True)
    start = 0
    for chunk, count in zip(values.tolist(), counts.tolist()):
        sl = slice(start, start + count)
        yield chunk, Entries(entries.positions[sl], entries.base[sl], [d[sl] for d in entries.deltas],
                             None if entries.eligible is None else [m[sl] for m in entries.eligible],
                             entries.topk[sl])
        start += count


def _trim(deltas: list[torch.Tensor], selections: list[Selection] | None, key: str,
          chunk: int) -> list[torch.Tensor]:
    """The deltas of one chunk's held entries trimmed as the merge pass trims the chunk (every tie of
    a threshold is held, in position order, so exact-count quotas pick the same entries)."""
    out = [d.clone() for d in deltas]
    if selections is not None:
        for t, values in enumerate(out):
            shrink_to_selection(selections[t], t, key, chunk, values)
    return out


def _redo(merger: Any) -> Iterator[Patch]:
    """Every merged tensor again with the exact statistics, as patches over the provisional output."""
    from mergekit_dpt.merge.stats import Statistics, global_selections

    plan: MergePlan = merger.plan
    request, inputs = plan.request(), plan.inputs
    stats: Statistics = merger.stats
    top_k = request.top_k
    assert top_k is not None  # only the top-K fold fails
    stats.selections[top_k.label] = global_selections(top_k, inputs, None, plan.params, plan.seed, None, plan.device)
    again = type(merger)(plan, stats)
    if request.majority_sign:
        stats.sums[MAJORITY] = sum(again.majority_contribution(key) for key in inputs.keys)
    merged = set(inputs.keys)
    for piece in again.pieces(in_pieces=True):
        if inputs.aliases.get(piece.name, piece.name) in merged:
            start = 0 if piece.start is None else piece.start
            flat = piece.value.reshape(-1)
            yield piece.name, torch.arange(start, start + flat.numel()), flat
    merger.nonfinite = again.nonfinite
