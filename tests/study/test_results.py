"""Results as data: the JSON schema both ways, aggregation over runs, the best values."""

from __future__ import annotations

import json

import pytest

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.study import MethodResult, StudyResult, aggregate
from mergekit_dpt.study.results import METRICS, SCHEMA_VERSION, best_values
from tests.study.helpers import metrics, study


def test_json_round_trip_keeps_everything() -> None:
    result = study()
    raw = json.loads(json.dumps(result.to_json()))
    assert raw["schema"] == SCHEMA_VERSION
    assert {"config", "data", "seed", "methods", "overlap", "dpt", "timings", "wall_seconds", "machine"} <= set(raw)
    assert set(METRICS) | {"gt_collision_rate"} <= set(raw["methods"][0]["metrics"])
    assert StudyResult.from_json(raw) == result


def test_schema_and_metrics_are_checked() -> None:
    raw = study().to_json() | {"schema": 99}
    with pytest.raises(ParameterError, match="schema"):
        StudyResult.from_json(raw)
    with pytest.raises(ParameterError, match="lacks metrics"):
        MethodResult("x", "method", False, {"plan_ade": 1.0})
    with pytest.raises(ParameterError, match="kind"):
        MethodResult("x", "baseline", False, metrics())


def test_aggregate_mean_and_std_over_runs() -> None:
    rows = aggregate([study(0, 0.0), study(1, 0.02)], names=["DPT + SM", "TIES", "missing"])
    assert [r.name for r in rows] == ["DPT + SM", "TIES"]
    sm = rows[0]
    assert sm.n == 2 and sm.mean["plan_ade"] == pytest.approx(0.44)
    assert sm.std is not None and sm.std["plan_ade"] == pytest.approx(0.02 / 2**0.5)
    single = aggregate([study()])
    assert all(r.std is None for r in single)


def test_best_values_ignore_references() -> None:
    rows = aggregate([study()])
    best = best_values(rows)
    assert best["plan_ade"] == pytest.approx(0.42)  # DPT + SM + JR; the plan fine-tune (0.40) is a reference
    assert best["pred_ade"] == pytest.approx(0.37)
