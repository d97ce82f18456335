"""Each step on its own, against naive reference formulas; the fast selection paths against the selector."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mergekit_dpt.merge import rowsteps, steps
from mergekit_dpt.merge.selection import chunk_name, chunk_slices, selection_mask, shrink_to_selection
from mergekit_dpt.select import MappingSource, TieRule, keep_count, select_scoped

values = st.lists(st.sampled_from([-1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 1.0, 2.0]), min_size=1, max_size=12)


def _naive_disjoint(weighted: list[torch.Tensor], weights: list[float], sign: torch.Tensor, mode: str) -> torch.Tensor:
    out = torch.zeros_like(sign)
    for i in range(sign.numel()):
        agree = [(d[i].item(), w) for d, w in zip(weighted, weights) if d[i] * sign[i] > 0]
        if not agree:
            continue
        if mode == "mean":
            den = sum(w for _, w in agree)
            out[i] = sum(v for v, _ in agree) / (den if den != 0 else 1)
        elif mode == "sum":
            out[i] = sum(v for v, _ in agree)
        else:
            out[i] = sign[i] * max(abs(v) for v, _ in agree)
    return out


@settings(max_examples=60, deadline=None)
@given(st.lists(values, min_size=1, max_size=3), st.sampled_from(["mean", "sum", "max"]),
       st.sampled_from([0.0, 1.0, -1.0]), st.sampled_from([1.0, 0.5, 2.0, -1.0]))
def test_elect_and_disjoint_merge_match_the_definition(rows: list[list[float]], mode: str, zero: float,
                                                       w: float) -> None:
    n = min(len(r) for r in rows)
    weighted = [torch.tensor(r[:n]) * w for r in rows]
    weights = [w] * len(rows)
    total = torch.stack(weighted).sum(0)
    sign = steps.elect_sign(weighted, zero)
    expected_sign = torch.where(total == 0, torch.tensor(zero), torch.sign(total))
    assert torch.equal(sign, expected_sign)
    before = [d.clone() for d in weighted]
    merged = steps.disjoint_merge(weighted, weights, sign, mode)
    assert torch.allclose(merged, _naive_disjoint(weighted, weights, sign, mode))
    assert all(torch.equal(a, b) for a, b in zip(before, weighted))  # inputs untouched


@settings(max_examples=60, deadline=None)
@given(values, st.sampled_from([0.0, 0.25, 0.5, 1.0]), st.booleans())
def test_shrink_equals_masking(row: list[float], threshold: float, inclusive: bool) -> None:
    x = torch.tensor(row)
    keep = x.abs() >= threshold if inclusive else x.abs() > threshold
    assert torch.equal(steps.shrink(x, threshold, inclusive), steps.trim(x, keep))


@pytest.mark.parametrize("rule", list(TieRule))
@pytest.mark.parametrize("percent", [10, 50, 90])
def test_shrink_to_selection_equals_the_selection_mask(rule: TieRule, percent: float) -> None:
    gen = torch.Generator().manual_seed(int(percent))
    x = (torch.randint(-6, 7, (3000,), generator=gen).float() / 4)  # many ties and zeros
    slices = chunk_slices(x.numel())
    names = [chunk_name(0, "w", c) for c in range(len(slices))]
    sel = select_scoped(MappingSource(dict(zip(names, [x[s] for s in slices]))),
                        [(0, keep_count(x.numel(), percent))], rule, dict.fromkeys(names, 0))[0]
    for c, sl in enumerate(slices):
        masked = steps.trim(x[sl], selection_mask(sel, 0, "w", c, x[sl], None))
        fast = x[sl].clone()
        shrink_to_selection(sel, 0, "w", c, fast)
        assert torch.equal(fast, masked)


def test_masked_sum_and_stitch() -> None:
    deltas = [torch.tensor([1.0, 2.0, 3.0]), torch.tensor([3.0, -2.0, 1.0])]
    masks = [torch.tensor([True, True, False]), torch.tensor([True, False, False])]
    assert steps.masked_sum(deltas, masks, [1.0, 0.5]).tolist() == [2.5, 2.0, 0.0]
    assert steps.stitch(deltas, masks, [1.0, 1.0]).tolist() == [2.0, 2.0, 0.0]


def test_random_keep_is_seeded_and_has_the_right_rate() -> None:
    a = steps.random_keep(100_000, 0.3, torch.Generator().manual_seed(1))
    b = steps.random_keep(100_000, 0.3, torch.Generator().manual_seed(1))
    c = steps.random_keep(100_000, 0.3, torch.Generator().manual_seed(2))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert abs(a.float().mean().item() - 0.7) < 0.01
    assert not steps.random_keep(10, 1.0, torch.Generator()).any()
    delta = torch.ones(4)
    assert steps.drop_and_rescale(delta, torch.zeros(4, dtype=torch.bool), 1.0).tolist() == [0.0] * 4


def test_l1_rescale_factor() -> None:
    assert steps.l1_rescale_factor(4.0, 2.0) == 2.0
    assert steps.l1_rescale_factor(4.0, 0.0) == 1.0


def test_rank_window_breaks_ties_by_position() -> None:
    row = torch.tensor([[1.0, 1.0, 1.0, 0.5], [0.1, 0.2, 0.3, 0.4]])
    assert steps.rank_window(row, 1, 2).int().tolist() == [[0, 1, 1, 0], [0, 1, 1, 0]]


def test_della_probabilities_rows_and_single_entries() -> None:
    probs = steps.della_probabilities(torch.tensor([[3.0, 1.0, 2.0], [0.0, 0.0, 5.0]]), 0.5, 0.1)
    assert torch.allclose(probs, torch.tensor([[0.6, 0.4, 0.5], [0.4, 0.5, 0.6]]))
    assert torch.allclose(steps.della_probabilities(torch.tensor([[2.0]]), 0.7, 0.1), torch.tensor([[0.7]]))


def test_binarize_of_zeros() -> None:
    sign, alpha = steps.binarize(torch.zeros(3))
    assert alpha == 0.0 and sign.tolist() == [0.0, 0.0, 0.0]


def test_consensus_mask_counts() -> None:
    masks = [torch.tensor([True, False, True]), torch.tensor([True, True, False])]
    assert steps.consensus_mask(masks, 2).tolist() == [True, False, False]
    assert steps.consensus_mask(masks, 0).tolist() == [True, True, True]


def test_disjoint_merge_rejects_unknown_modes() -> None:
    with pytest.raises(ValueError, match="mode"):
        steps.disjoint_merge([torch.ones(2)], [1.0], torch.ones(2), "median")


@pytest.mark.parametrize("kind", ["normal", "ties", "zeros"])
def test_rank_window_equals_the_stable_sort(kind: str) -> None:
    """The threshold form of the rank window selects exactly what ranking by a stable sort selects."""
    gen = torch.Generator().manual_seed(3)
    for shape in [(64, 512), (1, 1000), (7, 5), (300, 301)]:
        x = torch.randn(shape, generator=gen)
        if kind == "ties":
            x = torch.round(x * 3) / 3  # many equal magnitudes, of both signs
        if kind == "zeros":
            x[:, ::3] = 0.0
            x[:, 1::5] = -0.0
        n = shape[-1]
        windows = [(0, n // 7), (n // 100, n * 15 // 100), (0, n), (n, 0), (1, n - 1), (0, 0), (n // 2, n // 2 + 1)]
        for drop, keep in windows:
            expected = rowsteps._sorted_rank_window(x.abs(), drop, keep)
            assert torch.equal(steps.rank_window(x, drop, keep), expected), (shape, drop, keep)
            assert int(expected.sum()) == x.shape[0] * max(0, min(keep, n - drop))


def test_rank_window_with_nan_uses_the_sort() -> None:
    row = torch.tensor([[1.0, float("nan"), 3.0, 2.0]])
    assert steps.rank_window(row, 0, 2).tolist() == [[False, True, True, False]]  # NaN sorts above every number
