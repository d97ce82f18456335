"""Exact top-K selection: hand-made cases, the §11.3 scope vectors, and sort-based properties."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.select import TieRule, keep_count, masks_of, radix, select_ranks, select_topk, topk_mask

SCOPE = {"w": torch.tensor([[0.125, 0.25], [0.375, 0.5]]), "b": torch.tensor([0.0625, 0.03125])}


def _as_lists(masks: dict[str, torch.Tensor]) -> dict[str, list]:
    return {k: v.int().tolist() for k, v in masks.items()}


@pytest.mark.parametrize(
    ("rule", "expected"),
    [
        ("exact_ge", {"w": [[0, 1], [1, 1]], "b": [0, 0]}),
        ("exact_count", {"w": [[0, 1], [1, 1]], "b": [0, 0]}),
        ("ties_reference", {"w": [[1, 1], [1, 1]], "b": [0, 0]}),
        ("strict_gt", {"w": [[0, 0], [1, 1]], "b": [0, 0]}),
    ],
)
def test_global_scope_vectors_of_section_11_3(rule: str, expected: dict) -> None:
    sel = select_topk(SCOPE, 50, rule=rule)
    assert _as_lists(masks_of(sel, SCOPE)) == expected


def test_per_tensor_scope_vector_of_section_11_3() -> None:
    assert topk_mask(SCOPE["w"], 50, rule="exact_ge").int().tolist() == [[0, 0], [1, 1]]
    assert topk_mask(SCOPE["b"], 50, rule="exact_ge").int().tolist() == [1, 0]


def test_keep_count_is_exact_decimal_floor() -> None:
    assert keep_count(1000, 0.1) == 1
    assert keep_count(6, 50) == 3
    assert keep_count(7, 50) == 3
    assert keep_count(100, 100) == 100
    assert keep_count(3, 1) == 0
    for bad in (0, -1, 100.5, float("nan")):
        with pytest.raises(ParameterError, match="outside"):
            keep_count(10, bad)


def test_exact_count_breaks_ties_by_position_across_tensors() -> None:
    scope = {"a": torch.tensor([1.0, 2.0, 2.0]), "b": torch.tensor([2.0, 3.0, -2.0])}
    sel = select_topk(scope, count=3)  # 3 kept; a_3 = 2 with four ties, two of them kept
    assert sel.threshold == 2.0
    assert _as_lists(masks_of(sel, scope)) == {"a": [0, 1, 1], "b": [0, 1, 0]}
    ge = select_topk(scope, count=3, rule="exact_ge")
    assert ge.kept == 5
    gt = select_topk(scope, count=3, rule="strict_gt")
    assert gt.kept == 1


def test_ties_reference_edge_cases() -> None:
    x = {"t": torch.tensor([0.5, -0.25, 0.5, 0.125])}
    everything = select_topk(x, 100, rule="ties_reference")
    assert everything.keep_all and everything.kept == 4
    none_requested = select_topk(x, count=0, rule="ties_reference")  # keeps the entries equal to max
    assert none_requested.mask("t", x["t"]).int().tolist() == [1, 0, 1, 0]
    assert select_topk(x, count=0).kept == 0


def test_eligibility_excludes_coordinates() -> None:
    x = {"t": torch.tensor([5.0, 4.0, 3.0, 2.0, 1.0])}
    eligible = {"t": torch.tensor([False, True, False, True, True])}
    sel = select_topk(x, count=2, eligible=eligible)
    assert sel.mask("t", x["t"], eligible["t"]).int().tolist() == [0, 1, 0, 1, 0]
    assert sel.n == 3


def test_nan_and_inf_sort_as_largest() -> None:
    x = {"t": torch.tensor([1.0, float("inf"), float("nan"), -3.0])}
    sel = select_topk(x, count=2)
    assert sel.mask("t", x["t"]).int().tolist() == [0, 1, 1, 0]


def test_float64_scopes_use_wide_keys() -> None:
    a = 1.0 + 2.0**-40  # equal to 1.0 in float32
    x = {"t": torch.tensor([1.0, a, 0.5], dtype=torch.float64)}
    assert select_topk(x, count=1).mask("t", x["t"]).int().tolist() == [0, 1, 0]


def _sorted_threshold(tensors: dict[str, torch.Tensor], k: int) -> float:
    wide = torch.float64 if any(t.dtype == torch.float64 for t in tensors.values()) else torch.float32
    flat = torch.cat([t.reshape(-1).to(wide).abs() for t in tensors.values()])
    return float(torch.sort(flat, descending=True).values[k - 1])


def _reference_exact_count(tensors: dict[str, torch.Tensor], k: int) -> dict[str, list]:
    """Stable sort on (-|x|, position) and keep the first k: the exact_count definition."""
    wide = torch.float64 if any(t.dtype == torch.float64 for t in tensors.values()) else torch.float32
    flat = torch.cat([t.reshape(-1).to(wide).abs() for t in tensors.values()])
    order = torch.sort(flat, descending=True, stable=True).indices[:k]
    keep = torch.zeros(flat.numel(), dtype=torch.bool)
    keep[order] = True
    out, start = {}, 0
    for name, t in tensors.items():
        out[name] = keep[start : start + t.numel()].reshape(t.shape).int().tolist()
        start += t.numel()
    return out


DTYPES = [torch.float32, torch.float16, torch.bfloat16, torch.float64]


@st.composite
def scopes(draw: st.DrawFn) -> dict[str, torch.Tensor]:
    n_tensors = draw(st.integers(1, 4))
    seed = draw(st.integers(0, 2**31 - 1))
    ties = draw(st.sampled_from(["none", "heavy", "all"]))
    gen = torch.Generator().manual_seed(seed)
    out = {}
    for i in range(n_tensors):
        shape = tuple(draw(st.lists(st.integers(1, 7), min_size=0, max_size=3)))
        dtype = draw(st.sampled_from(DTYPES))
        x = torch.randn(shape, generator=gen, dtype=torch.float64)
        if ties == "heavy":
            x = torch.round(x * 2) / 2
        elif ties == "all":
            x = torch.full(shape, -0.75, dtype=torch.float64)
        out[f"p{i}"] = x.to(dtype)
    return out


@settings(max_examples=150, deadline=None)
@given(scopes(), st.floats(0.5, 100.0), st.booleans())
def test_streamed_threshold_equals_sort(tensors: dict[str, torch.Tensor], percent: float, narrow: bool) -> None:
    n = sum(t.numel() for t in tensors.values())
    k = max(1, keep_count(n, percent))
    old = radix.GATHER_LIMIT
    radix.GATHER_LIMIT = 0 if narrow else old  # force the histogram-refinement path
    try:
        sel = select_topk(tensors, count=k)
        ge = select_topk(tensors, count=k, rule=TieRule.EXACT_GE)
    finally:
        radix.GATHER_LIMIT = old
    assert sel.threshold == _sorted_threshold(tensors, k)
    assert _as_lists(masks_of(sel, tensors)) == _reference_exact_count(tensors, k)
    assert sel.kept == k == sum(int(m.sum()) for m in masks_of(sel, tensors).values())
    thr = _sorted_threshold(tensors, k)
    wide = torch.float64 if any(t.dtype == torch.float64 for t in tensors.values()) else torch.float32
    expect_ge = sum(int((t.to(wide).abs() >= thr).sum()) for t in tensors.values())
    assert ge.kept == expect_ge == sum(int(m.sum()) for m in masks_of(ge, tensors).values())


def test_many_counts_share_passes_and_match_sort() -> None:
    gen = torch.Generator().manual_seed(3)
    tensors = {f"t{i}": torch.randn(997 * (i + 1), generator=gen) for i in range(6)}
    n = sum(t.numel() for t in tensors.values())
    counts = [keep_count(n, p) for p in (1, 10, 25, 50)]
    calls = []

    class Counting:
        def names(self):
            return list(tensors)

        def dtype(self, name):
            return tensors[name].dtype

        def numel(self, name):
            return tensors[name].numel()

        def values(self, name):
            calls.append(name)
            return tensors[name]

    sels = select_ranks(Counting(), counts)
    assert [s.threshold for s in sels] == [_sorted_threshold(tensors, k) for k in counts]
    assert len(calls) == 2 * len(tensors)  # one histogram pass + one gather pass, for all four K


def _sampler_of(tensors: dict[str, torch.Tensor]):
    calls = []

    def sampler(name: str, step: int) -> torch.Tensor:
        calls.append(name)
        return tensors[name].reshape(-1)[::step]

    return sampler, calls


def test_bracketed_selection_equals_radix_and_falls_back(monkeypatch: pytest.MonkeyPatch) -> None:
    from mergekit_dpt.select import bracket, select_scoped

    monkeypatch.setattr(bracket, "SAMPLE_TARGET", 256)
    monkeypatch.setattr(bracket, "MIN_STEP", 4)
    gen = torch.Generator().manual_seed(5)
    tensors = {f"t{i}": torch.randn(3000 + 17 * i, generator=gen) for i in range(5)}
    tensors["t2"][:500] = 0.75  # heavy ties
    n = sum(t.numel() for t in tensors.values())
    requests = [(0, keep_count(n, p)) for p in (0.5, 1, 5, 60)]
    for rule in ("exact_count", "exact_ge", "strict_gt"):
        plain = select_scoped(tensors, requests, rule)
        sampler, calls = _sampler_of(tensors)
        fast = select_scoped(tensors, requests, rule, sampler=sampler)
        assert calls and [s.threshold for s in fast] == [s.threshold for s in plain]
        assert [s.kept for s in fast] == [s.kept for s in plain]
        for a, b in zip(fast, plain):
            assert _as_lists(masks_of(a, tensors)) == _as_lists(masks_of(b, tensors))

    def liar(name: str, step: int) -> torch.Tensor:  # a sample of the largest values only: brackets too high
        return torch.full((tensors[name].numel() // step,), 1e6)

    lied = select_scoped(tensors, requests, "exact_count", sampler=liar)
    assert [s.threshold for s in lied] == [s.threshold for s in select_scoped(tensors, requests)]
