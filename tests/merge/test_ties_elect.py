"""TIES with non-unit weights: mergekit's rule (sign of the weighted sum, divided by the summed weights
of the agreeing tasks) and PEFT's (`elect=unweighted`: sign of the plain sum, divided by the count of
agreeing tasks), against values computed by hand."""

from __future__ import annotations

import pytest

from tests.merge.mergehelpers import merged_w

TAUS = [[1.0, -1.0, 0.5], [-1.5, -0.5, 0.5]]
THETA0 = [0.0, 0.0, 0.0]
COMMON = {"k": 100, "scope": "tensor", "zero_sign": "positive", "weights": (2.0, 1.0)}


def test_weighted_election_is_mergekits() -> None:
    # weighted deltas [2, -2, 1] and [-1.5, -0.5, 0.5]; sums 0.5, -2.5, 1.5 -> signs +, -, +
    # agreeing: {2} / 2 = 1; (-2 - 0.5) / 3; (1 + 0.5) / 3
    out = merged_w("ties", TAUS, THETA0, **COMMON)
    assert out == pytest.approx([1.0, -2.5 / 3, 0.5], abs=1e-7)


def test_unweighted_election_is_pefts() -> None:
    # plain sums -0.5, -1.5, 1.0 -> signs -, -, +; weighted agreeing entries over their count:
    # {-1.5} / 1; (-2 - 0.5) / 2; (1 + 0.5) / 2
    out = merged_w("ties", TAUS, THETA0, elect="unweighted", **COMMON)
    assert out == pytest.approx([-1.5, -1.25, 0.75], abs=1e-7)


def test_the_rules_agree_with_unit_weights() -> None:
    unit = {**COMMON, "weights": (1.0, 1.0)}
    assert merged_w("ties", TAUS, THETA0, **unit) == merged_w("ties", TAUS, THETA0, elect="unweighted", **unit)


def test_unweighted_election_equals_peft_ties() -> None:
    torch = pytest.importorskip("torch")
    merge_utils = pytest.importorskip("peft.utils.merge_utils")
    gen = torch.Generator().manual_seed(3)
    taus = [torch.randn(64, generator=gen) for _ in range(3)]
    weights = (0.7, 1.8, 1.1)
    expected = merge_utils.ties(taus, torch.tensor(weights), density=0.5)
    ours = merged_w("ties", [t.tolist() for t in taus], [0.0] * 64, k=50, scope="tensor", zero_sign="positive",
                    rule="exact_count", weights=weights, elect="unweighted")
    assert torch.allclose(torch.tensor(ours), expected, atol=1e-6)
