"""Overlap(K) and the per-group categories against hand-computed and independent expectations."""

from __future__ import annotations

import itertools

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mergekit_dpt.analysis import analyze
from mergekit_dpt.errors import ParameterError
from mergekit_dpt.taskvector import TaskVector

# Two tasks over 10 coordinates in two groups. Magnitude order is built so that the top-K masks
# are known by hand: at K = 20% each task keeps 2 coordinates, at K = 50% it keeps 5.
PLAN = {"layers.0.w": torch.tensor([9.0, 8.0, 7.0, 6.0, 5.0]), "layers.1.w": torch.tensor([0.1, 0.2, 0.3, 0.4, 0.5])}
PRED = {"layers.0.w": torch.tensor([-0.1, 8.5, -0.3, 0.2, 0.4]), "layers.1.w": torch.tensor([0.5, 0.6, 9.5, -9.0, 7.5])}


def _report(k=(20, 50), **kwargs):
    vectors = [TaskVector.from_dict(PLAN), TaskVector.from_dict(PRED)]
    return analyze(None, vectors, names=["plan", "pred"], k=k, **kwargs)


def test_hand_computed_overlap_and_groups() -> None:
    report = _report()
    k20, k50 = report.results
    # plan top-2: layers.0[0], layers.0[1]; pred top-2: layers.1[2], layers.1[3] -> disjoint
    assert (k20.active, k20.conflict, k20.union, k20.overlap_percent) == ({"plan": 2, "pred": 2}, 0, 4, 0.0)
    # plan top-5: layers.0[0..4]; pred top-5: layers.1[2], layers.1[3], layers.0[1], layers.1[4], layers.1[1]
    assert k50.conflict == 1 and k50.union == 9
    assert k50.overlap_percent == pytest.approx(100 / 9)
    g0, g1 = k50.groups
    assert (g0.name, g0.only, g0.conflict, g0.inactive) == ("layers.0", {"plan": 4, "pred": 0}, 1, 0)
    assert (g1.name, g1.only, g1.conflict, g1.inactive) == ("layers.1", {"plan": 0, "pred": 4}, 0, 1)
    assert k50.pairs[0].same_sign == 1  # the shared coordinate (8.0 vs 8.5) agrees in sign
    assert k20.thresholds == {"plan": 8.0, "pred": 9.0}


def test_json_contract_keys() -> None:
    data = _report().to_json()
    assert data["tasks"] == ["plan", "pred"] and data["num_params"] == 10
    result = data["results"][1]
    assert {"k", "overlap_percent", "active", "conflict", "union", "groups"} <= set(result)
    assert {"name", "num_params", "only", "conflict", "inactive"} <= set(result["groups"][0])


def test_scopes_differ_as_expected() -> None:
    group = _report(k=(20,), scope="group").results[0]
    # per group: each task keeps 1 coordinate per group of 5 (floor(5 * 0.2) = 1)
    assert group.active == {"plan": 2, "pred": 2}
    # layers.0: plan keeps [0] (9.0), pred keeps [1] (8.5); layers.1: plan keeps [4], pred keeps [2]
    assert [g.only for g in group.groups] == [{"plan": 1, "pred": 1}, {"plan": 1, "pred": 1}]
    assert group.conflict == 0
    assert _report(k=(20,)).results[0].groups[1].only == {"plan": 0, "pred": 2}  # global scope differs
    tensor = _report(k=(20,), scope="tensor").results[0]
    assert tensor.active == group.active  # one tensor per group here


def test_k_validation() -> None:
    for bad in ((0,), (101,), (-5,)):
        with pytest.raises(ParameterError):
            _report(k=bad)


def _brute(vectors: list[dict[str, torch.Tensor]], k_percent: float, groups: dict[str, str]):
    names = sorted(vectors[0])
    flat = [torch.cat([v[n].reshape(-1) for n in names]) for v in vectors]
    group_ids = list(itertools.chain.from_iterable([groups[n]] * vectors[0][n].numel() for n in names))
    d = flat[0].numel()
    k = int(d * k_percent // 100)
    masks = []
    for f in flat:
        order = torch.sort(f.abs(), descending=True, stable=True).indices[:k]
        m = torch.zeros(d, dtype=torch.bool)
        m[order] = True
        masks.append(m & (f != 0))  # a coordinate the task left at zero is never active
    count = sum(m.int() for m in masks)
    per_group = {}
    for g in sorted(set(group_ids)):
        sel = torch.tensor([gi == g for gi in group_ids])
        per_group[g] = (
            [int((masks[t] & (count == 1) & sel).sum()) for t in range(len(masks))],
            int(((count >= 2) & sel).sum()),
            int(((count == 0) & sel).sum()),
        )
    return int((count >= 2).sum()), int((count >= 1).sum()), per_group


@settings(max_examples=25, deadline=None)
@given(st.integers(2, 4), st.integers(0, 10_000), st.sampled_from([(1.0,), (10.0, 50.0), (5.0, 25.0, 75.0, 100.0)]))
def test_matches_independent_computation(num_tasks: int, seed: int, ks: tuple[float, ...]) -> None:
    gen = torch.Generator().manual_seed(seed)
    shapes = {"a.0.w": (7, 3), "a.1.w": (11,), "emb": (5, 2)}
    vectors = [{n: torch.round(torch.randn(s, generator=gen) * 4) / 4 for n, s in shapes.items()}
               for _ in range(num_tasks)]
    report = analyze(None, [TaskVector.from_dict(v) for v in vectors], k=ks)
    groups = {"a.0.w": "a.0", "a.1.w": "a.1", "emb": "emb"}
    for result in report.results:
        conflict, union, per_group = _brute(vectors, result.k, groups)
        assert (result.conflict, result.union) == (conflict, union)
        for g in result.groups:
            only, g_conflict, inactive = per_group[g.name]
            assert list(g.only.values()) == only and g.conflict == g_conflict and g.inactive == inactive


def test_cosine_and_sign_agreement() -> None:
    a = {"w": torch.tensor([1.0, 2.0, -3.0, 4.0])}
    report = analyze(None, [TaskVector.from_dict(a), TaskVector.from_dict({"w": -a["w"]})], k=(100,))
    assert report.cosine[0][1] == pytest.approx(-1.0)
    assert report.results[0].pairs[0].sign_agreement == 0.0


@settings(max_examples=30, deadline=None)
@given(
    st.integers(2, 4),
    st.integers(0, 10_000),
    st.sampled_from(["exact_count", "exact_ge", "strict_gt", "ties_reference"]),
    st.sampled_from(["global", "group"]),
    st.sampled_from([(1.0, 10.0, 25.0, 50.0), (5.0, 33.3, 100.0), (50.0,)]),
    st.sampled_from([torch.float32, torch.float64, torch.bfloat16]),
)
def test_two_pass_analysis_equals_three_pass(num_tasks, seed, rule, scope, ks, dtype) -> None:
    gen = torch.Generator().manual_seed(seed)
    shapes = {"a.0.w": (40, 3), "a.1.w": (77,), "emb": (9,)}
    vectors = [TaskVector.from_dict({n: (torch.round(torch.randn(s, generator=gen) * 3) / 3).to(dtype)
                                     for n, s in shapes.items()}) for _ in range(num_tasks)]
    fused = analyze(None, vectors, k=ks, rule=rule, scope=scope, method="fused", count_zeros=True).to_json()
    three = analyze(None, vectors, k=ks, rule=rule, scope=scope, method="three_pass", count_zeros=True).to_json()
    assert fused == three
    auto = analyze(None, vectors, k=ks, rule=rule, scope=scope).to_json()  # zeros inactive: fused or fallback
    assert auto == analyze(None, vectors, k=ks, rule=rule, scope=scope, method="three_pass").to_json()


def test_untouched_coordinates_are_never_active() -> None:
    """DPT-like vectors: disjoint supports. Overlap is 0 at every K, also past the non-zero share."""
    a = torch.zeros(100)
    b = torch.zeros(100)
    a[:40] = torch.linspace(1, 2, 40)
    b[40:80] = -torch.linspace(1, 2, 40)
    vectors = [TaskVector.from_dict({"w": a}), TaskVector.from_dict({"w": b})]
    for rule in ("exact_count", "exact_ge", "ties_reference"):
        report = analyze(None, vectors, k=(10, 40, 50, 90, 100), rule=rule)
        assert [r.overlap_percent for r in report.results] == [0.0] * 5
        assert report.result(90).active == {"<task vector 0>": 40, "<task vector 1>": 40}
        counted = analyze(None, vectors, k=(50,), rule=rule, count_zeros=True).results[0]
        assert counted.conflict > 0  # with --count-zeros, the zero ties fill the masks and collide
    three = analyze(None, vectors, k=(10, 50), method="three_pass").to_json()
    assert three == analyze(None, vectors, k=(10, 50)).to_json()


def test_the_base_comes_first_as_in_merge_and_extract():
    import pytest

    from mergekit_dpt.errors import ParameterError

    vectors = [TaskVector.from_dict(PLAN), TaskVector.from_dict(PRED)]
    with pytest.raises(ParameterError, match="the base comes first"):
        analyze(vectors, vectors)  # the old order, analyze(inputs, base=...), is refused with the new one
    assert analyze(None, vectors, k=(50,)).to_json() == analyze(inputs=vectors, base=None, k=(50,)).to_json()
