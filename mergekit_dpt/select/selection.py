"""Top-K% selections over a scope of tensors, and the masks they induce."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch

from mergekit_dpt.select.bracket import Sampler
from mergekit_dpt.select.keys import exclude_ineligible, key_dtype, key_to_float, magnitude_keys
from mergekit_dpt.select.radix import RankQuery, find_ranks, scope_sizes
from mergekit_dpt.select.rules import TieRule, keep_count, requested_rank
from mergekit_dpt.select.source import Eligibility, TensorSource, as_source, eligible_of


@dataclass(frozen=True)
class Selection:
    """Which coordinates of a scope a top-k rule keeps.

    ``threshold_key`` is the integer key (see :mod:`~mergekit_dpt.select.keys`) of the rule's
    threshold magnitude, or None when the rule keeps everything (``keep_all``) or nothing. Under
    ``exact_count``, ``tie_quota`` says how many threshold-equal coordinates each tensor keeps.
    """

    rule: TieRule
    n: int  # eligible coordinates in the scope
    k: int  # requested count
    kept: int  # coordinates the masks hold in total
    threshold_key: int | None
    threshold: float | None  # the threshold magnitude (the rule's a_k or a_{k+1})
    keep_all: bool
    key_dtype: torch.dtype
    tie_quota: Mapping[str, int]

    def mask(self, name: str, values: torch.Tensor, eligible: torch.Tensor | None = None) -> torch.Tensor:
        """The bool mask (shape of ``values``) this selection keeps in tensor ``name``."""
        if self.keep_all or self.threshold_key is None:
            full = torch.full(values.shape, self.keep_all, dtype=torch.bool, device=values.device)
            return full if eligible is None else full & eligible
        keys = magnitude_keys(values, self.key_dtype)
        if eligible is not None:
            exclude_ineligible(keys, eligible)
        return self.mask_keys(name, keys).reshape(values.shape)

    def mask_keys(self, name: str, keys: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """The flat mask from precomputed flat keys (excluded coordinates carry key -1).

        ``out``: an optional bool buffer of ``keys.numel()`` elements to write the mask into.
        """
        if out is None:
            out = torch.empty(keys.shape, dtype=torch.bool, device=keys.device)
        if self.keep_all or self.threshold_key is None:
            return torch.ge(keys, 0, out=out) if self.keep_all else out.fill_(False)
        if self.rule is TieRule.STRICT_GT:
            return torch.gt(keys, self.threshold_key, out=out)
        if self.rule is TieRule.EXACT_COUNT:
            torch.gt(keys, self.threshold_key, out=out)
            quota = self.tie_quota.get(name, 0)
            if quota:
                ties = torch.nonzero(keys == self.threshold_key).reshape(-1)[:quota]
                out[ties] = True
            return out
        return torch.ge(keys, self.threshold_key, out=out)


def _empty(rule: TieRule, n: int, k: int, kdtype: torch.dtype, keep_all: bool) -> Selection:
    return Selection(rule, n, k, n if keep_all else 0, None, None, keep_all, kdtype, {})


def select_ranks(
    source: TensorSource | Mapping[str, torch.Tensor],
    counts: Sequence[int],
    rule: TieRule | str = TieRule.EXACT_COUNT,
    eligible: Eligibility = None,
) -> list[Selection]:
    """One selection per requested count ``k``, all in shared streaming passes over one scope."""
    return select_scoped(source, [(0, k) for k in counts], rule, None, eligible)


def select_scoped(
    source: TensorSource | Mapping[str, torch.Tensor],
    requests: Sequence[tuple[int, int]],
    rule: TieRule | str = TieRule.EXACT_COUNT,
    scope_of: Mapping[str, int] | None = None,
    eligible: Eligibility = None,
    sampler: Sampler | None = None,
) -> list[Selection]:
    """Selections for ``(scope, k)`` requests; tensors are assigned to scopes by ``scope_of``.

    ``sampler(name, step)``: optional cheap sampling of a tensor (one pass instead of two for small
    top percentiles; see :mod:`mergekit_dpt.select.bracket`). The answer is the same either way.
    """
    src = as_source(source)
    tie_rule = TieRule.parse(rule)
    names = list(src.names())
    scopes = scope_of if scope_of is not None else dict.fromkeys(names, 0)
    sizes = scope_sizes(src, scopes, eligible)
    kdtype = key_dtype(src.dtype(n) for n in names) if names else torch.int32
    ranks = [requested_rank(k, sizes.get(scope, 0), tie_rule) for scope, k in requests]
    queries = [RankQuery(scope, r) for (scope, _), r in zip(requests, ranks) if r is not None]
    answers = iter(find_ranks(src, queries, scopes, eligible, sampler)) if queries else iter(())
    out: list[Selection] = []
    for (scope, k), rank in zip(requests, ranks):
        n = sizes.get(scope, 0)
        if rank is None:
            out.append(_empty(tie_rule, n, k, kdtype, tie_rule is TieRule.TIES_REFERENCE and n > 0 and k >= n))
            continue
        ans = next(answers)
        members = [m for m in names if scopes[m] == scope]
        out.append(selection_from_answer(tie_rule, n, k, kdtype, ans.key, ans.num_greater, ans.num_equal,
                                ans.equal_per_tensor, members))
    return out


def selection_from_answer(
    rule: TieRule,
    n: int,
    k: int,
    kdtype: torch.dtype,
    key: int,
    greater: int,
    equal: int,
    equal_per_tensor: Mapping[str, int],
    order: Sequence[str],
) -> Selection:
    """The selection of rule ``rule`` whose threshold key is ``key``, given how many keys of the scope
    are greater and equal; ``equal_per_tensor`` and the position ``order`` place exact_count's ties."""
    quota: dict[str, int] = {}
    if rule is TieRule.EXACT_COUNT:
        budget = k - greater
        for name in order:
            if budget <= 0:
                break
            take = min(budget, equal_per_tensor.get(name, 0))
            if take:
                quota[name] = take
                budget -= take
        kept = k
    elif rule is TieRule.STRICT_GT:
        kept = greater
    else:
        kept = greater + equal
    return Selection(rule, n, k, kept, key, key_to_float(key, kdtype), False, kdtype, quota)


def select_topk(
    source: TensorSource | Mapping[str, torch.Tensor],
    percent: float | None = None,
    *,
    count: int | None = None,
    rule: TieRule | str = TieRule.EXACT_COUNT,
    eligible: Eligibility = None,
) -> Selection:
    """The top ``percent``% (or the top ``count``) coordinates of the whole scope by magnitude."""
    if (percent is None) == (count is None):
        raise TypeError("give exactly one of percent= or count=")
    src = as_source(source)
    if count is None:
        n = sum(scope_sizes(src, dict.fromkeys(src.names(), 0), eligible).values())
        count = keep_count(n, percent)  # type: ignore[arg-type]
    return select_ranks(src, [count], rule, eligible)[0]


def topk_mask(
    values: torch.Tensor,
    percent: float | None = None,
    *,
    count: int | None = None,
    rule: TieRule | str = TieRule.EXACT_COUNT,
    eligible: torch.Tensor | None = None,
) -> torch.Tensor:
    """The mask of one tensor on its own (per-tensor scope)."""
    source = {"t": values}
    elig = None if eligible is None else {"t": eligible}
    sel = select_topk(source, percent, count=count, rule=rule, eligible=elig)
    return sel.mask("t", values, eligible)


def masks_of(
    selection: Selection, tensors: Mapping[str, torch.Tensor], eligible: Eligibility = None
) -> dict[str, torch.Tensor]:
    """Every tensor's mask under ``selection`` (convenience for in-memory scopes)."""
    return {name: selection.mask(name, t, eligible_of(eligible, name)) for name, t in tensors.items()}
