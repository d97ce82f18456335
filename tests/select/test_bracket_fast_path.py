"""The in-memory bracket fast path of select (white-box: sized past its MIN_NUMEL) gives exactly the
radix selection, for every tie rule."""

from __future__ import annotations

import pytest
import torch

from mergekit_dpt.merge.selection import chunk_name, chunk_slices
from mergekit_dpt.select import MappingSource, TieRule, bracket_selection, keep_count, select_scoped
from mergekit_dpt.select.inmemory import MIN_NUMEL


@pytest.mark.parametrize("kind", ["normal", "ties", "zeros", "rounded"])
@pytest.mark.parametrize("percent", [1, 20, 50, 95])
def test_bracket_selection_is_exactly_the_radix_selection(kind: str, percent: float) -> None:
    gen = torch.Generator().manual_seed(percent)
    n = MIN_NUMEL + 12345
    x = torch.randn(n, generator=gen)
    if kind == "ties":
        x = torch.randint(-40, 41, (n,), generator=gen).float() / 8
    elif kind == "zeros":
        x = x * (torch.rand(n, generator=gen) > 0.6)
    elif kind == "rounded":
        x = (x * 50).round() / 50
    slices = chunk_slices(n)
    names = [chunk_name(0, "w", c) for c in range(len(slices))]
    for rule in TieRule:
        k = keep_count(n, percent)
        fast = bracket_selection(rule, x, k, n, slices, names)
        ref = select_scoped(MappingSource(dict(zip(names, [x[s] for s in slices]))), [(0, k)], rule,
                            dict.fromkeys(names, 0))[0]
        if fast is None:  # the bracket may miss; the caller then uses the radix selector
            continue
        assert (fast.k, fast.kept, fast.n, fast.threshold_key, dict(fast.tie_quota)) == \
            (ref.k, ref.kept, ref.n, ref.threshold_key, dict(ref.tie_quota))
