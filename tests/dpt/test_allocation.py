"""Budgets, per-step quotas, growth steps, order and forced-overlap arithmetic."""

from __future__ import annotations

from fractions import Fraction

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mergekit_dpt.dpt.allocation import Order, Schedule, resolve_order, resolve_shares
from mergekit_dpt.errors import ParameterError


def _schedule(scope: int, shares: dict[str, Fraction], steps: int, growth: Fraction = Fraction(1, 2),
              overlap: Fraction = Fraction(0), order: Order = Order.ALTERNATE) -> Schedule:
    return Schedule.build(list(shares), order, scope, shares, steps, growth, overlap)


@settings(max_examples=200, deadline=None)
@given(
    scope=st.integers(1, 10_000),
    share=st.fractions(min_value=Fraction(1, 1000), max_value=1),
    steps=st.integers(1, 500),
    growth=st.sampled_from([Fraction(1, 4), Fraction(1, 2), Fraction(3, 4), Fraction(1)]),
)
def test_quotas_spread_the_budget_evenly_and_meet_it_exactly(scope: int, share: Fraction, steps: int,
                                                             growth: Fraction) -> None:
    s = _schedule(scope, {"a": share}, steps, growth)
    quotas = [s.quota("a", i) for i in range(steps)]
    assert s.budgets["a"] == scope * share.numerator // share.denominator
    assert sum(quotas) == s.budgets["a"]
    grow = quotas[: s.growth_steps]
    assert max(grow) - min(grow) <= 1
    assert all(q == 0 for q in quotas[s.growth_steps :])
    assert s.growth_steps == max(1, steps * growth.numerator // growth.denominator)


def test_paper_ratios_and_phases() -> None:
    for growth, expected in ((Fraction(1, 4), 25), (Fraction(1, 2), 50), (Fraction(3, 4), 75)):
        s = _schedule(100, {"a": Fraction(1, 2)}, 100, growth)
        assert s.growth_steps == expected
        assert s.phase(expected - 1) == "growth" and s.phase(expected) == "frozen"


def test_default_shares_are_equal_and_checked() -> None:
    assert resolve_shares(["a", "b", "c"], None) == dict.fromkeys("abc", Fraction(1, 3))
    assert resolve_shares(["a", "b"], {"a": 0.3, "b": 0.7}) == {"a": Fraction(3, 10), "b": Fraction(7, 10)}
    with pytest.raises(ParameterError, match="add up to"):
        resolve_shares(["a", "b"], {"a": 0.6, "b": 0.5})
    with pytest.raises(ParameterError, match="missing"):
        resolve_shares(["a", "b"], {"a": 0.5})
    with pytest.raises(ParameterError, match=r"\(0, 1\]"):
        resolve_shares(["a"], {"a": 0})


def test_order_alternate_rotate_and_explicit() -> None:
    s = _schedule(10, {"a": Fraction(1, 3), "b": Fraction(1, 3), "c": Fraction(1, 3)}, 6, order=Order.ROTATE)
    assert [s.task_order(i) for i in range(4)] == [("a", "b", "c"), ("b", "c", "a"), ("c", "a", "b"), ("a", "b", "c")]
    assert resolve_order(["a", "b"], ["b", "a"]) == (Order.ALTERNATE, ("b", "a"))
    assert resolve_order(["a", "b"], "rotate") == (Order.ROTATE, ("a", "b"))
    with pytest.raises(ParameterError, match="every task exactly once"):
        resolve_order(["a", "b"], ["a", "a"])
    with pytest.raises(ParameterError, match="unknown order"):
        resolve_order(["a", "b"], "random")


def test_overlap_quota_is_a_floor_share() -> None:
    s = _schedule(100, {"a": Fraction(1, 2)}, 10, overlap=Fraction(3, 10))
    assert [s.overlap_quota(k) for k in (0, 1, 3, 4, 10)] == [0, 0, 0, 1, 3]
