"""The claim checks on hand-made numbers: each rule's holds / partly / does-not-hold cases."""

from __future__ import annotations

from typing import Any

import pytest

from mergekit_dpt.study import aggregate
from mergekit_dpt.study import claims as cl
from mergekit_dpt.study.report import combine
from tests.study.helpers import metrics, report, study


def _by_name(*runs: Any) -> dict[str, Any]:
    return {r.name: r for r in aggregate(list(runs))}


def test_a_rising_flat_and_falling_curves() -> None:
    assert cl.claim_a([report({1.0: 1.0, 10.0: 8.0, 50.0: 35.0})]).verdict == cl.HOLDS
    assert cl.claim_a([report({1.0: 1.0, 10.0: 9.0, 50.0: 8.0})]).verdict == cl.PARTLY
    assert cl.claim_a([report({1.0: 5.0, 50.0: 4.0})]).verdict == cl.FAILS
    mean = cl.mean_curve([report({10.0: 8.0, 50.0: 30.0}), report({10.0: 10.0, 50.0: 40.0})])
    assert mean == [(10.0, 9.0), (50.0, 35.0)]


def test_b_needs_zero_overlap_and_close_single_task_performance() -> None:
    rows = _by_name(study())
    zero = [report({10.0: 0.0, 50.0: 0.0})]
    assert cl.claim_b(rows, zero).verdict == cl.HOLDS  # DPT materials: plan +2.5%, pred +2.9%
    assert cl.claim_b(rows, [report({10.0: 0.0, 50.0: 0.5})]).verdict == cl.PARTLY
    far = study(names={"Plan fine-tune": (0.40, 0.4), "DPT plan material": (0.50, 0.4),
                       "Pred fine-tune": (0.4, 0.40), "DPT pred material": (0.4, 0.40)})
    assert cl.claim_b(_by_name(far), zero).verdict == cl.PARTLY
    assert "--count-zeros" in cl.claim_b(rows, zero, [report({50.0: 1.0})]).evidence


def test_c_and_d_count_metrics() -> None:
    rows = _by_name(study())
    c = cl.claim_c(rows)
    assert c.verdict == cl.HOLDS  # better on 5/6 against each (Col is a tie)
    assert c.numbers["TIES"]["better"] == 5 and c.numbers["Task Arithmetic"]["better"] == 5
    mixed = study(names={"DPT + SM": (0.43, 0.38), "Task Arithmetic": (0.46, 0.42), "TIES": (0.45, 0.41),
                         "Sparse Merging": (0.47, 0.37)})
    assert cl.claim_c(_by_name(mixed)).verdict == cl.PARTLY  # SM keeps the better prediction metrics
    assert cl.claim_d(rows).verdict == cl.HOLDS and cl.claim_d(rows).numbers["clearly"] is None
    worse = study(names={"DPT + SM": (0.40, 0.30), "DPT + SM + JR": (0.45, 0.35), "Task Arithmetic": (0.3, 0.2),
                         "TIES": (0.3, 0.2), "Sparse Merging": (0.3, 0.2)})
    assert cl.claim_d(_by_name(worse)).verdict == cl.FAILS
    assert cl.claim_c(_by_name(worse)).verdict == cl.FAILS


def _sweep(values: list[tuple[Any, float, float]]) -> list[dict[str, Any]]:
    return [{"setting": s, "metrics": metrics(p, q), "score": p + q} for s, p, q in values]


def test_e_monotone_degradation() -> None:
    up = _sweep([(0.0, 0.40, 0.30), (0.1, 0.41, 0.31), (0.3, 0.45, 0.33)])
    assert cl.claim_e(up).verdict == cl.HOLDS
    bumpy = _sweep([(0.0, 0.40, 0.30), (0.1, 0.39, 0.32), (0.3, 0.45, 0.33)])
    assert cl.claim_e(bumpy).verdict == cl.PARTLY
    down = _sweep([(0.0, 0.40, 0.30), (0.3, 0.38, 0.29)])
    assert cl.claim_e(down).verdict == cl.FAILS


def test_f_small_share_against_both_merged_ceiling() -> None:
    alloc = _sweep([("90:10", 0.40, 0.36), ("75:25", 0.40, 0.35), ("50:50", 0.41, 0.35), ("25:75", 0.42, 0.34),
                    ("10:90", 0.42, 0.34)])
    both = {t: [{"k": 10.0, "both": metrics(0.43, 0.37)}, {"k": 50.0, "both": metrics(0.44, 0.38)}]
            for t in ("plan", "pred")}
    assert cl.claim_f(alloc, both).verdict == cl.HOLDS
    tight = {t: [{"k": 10.0, "both": metrics(0.415, 0.355)}] for t in ("plan", "pred")}
    assert cl.claim_f(alloc, tight).verdict == cl.FAILS


@pytest.mark.parametrize(("auto", "verdict"), [(2.0, cl.HOLDS), (2.05, cl.PARTLY), (2.2, cl.FAILS)])
def test_auto_against_hand_picked(auto: float, verdict: str) -> None:
    rows = [{"setting": 1.0, "score": 2.1}, {"setting": 5.0, "score": 2.0}, {"setting": "auto", "score": auto}]
    assert cl.claim_auto("auto_k", "x", rows, "auto", 1.0).verdict == verdict


def test_combine_over_folds() -> None:
    yes, no = cl.Claim("a", "s", cl.HOLDS, "e"), cl.Claim("a", "s", cl.FAILS, "e")
    assert combine("a", "s", {"x": yes, "y": yes}).verdict == cl.HOLDS
    assert combine("a", "s", {"x": yes, "y": no}).verdict == cl.PARTLY
    assert combine("a", "s", {"x": no}).verdict == cl.FAILS
