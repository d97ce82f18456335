"""The test vectors of reference/merge-methods.md section 11, for every method and rule."""

from __future__ import annotations

import math

import pytest
import torch

from mergekit_dpt.merge import merge, steps
from mergekit_dpt.merge.context import TaskTensor, TensorStats
from mergekit_dpt.merge.methods import dare, ties
from mergekit_dpt.merge.methods.breadcrumbs import BreadcrumbsParams, breadcrumbs_prepare
from mergekit_dpt.merge.methods.tswitch import TSwitchParams, tswitch_prepare
from mergekit_dpt.merge.params import parse_params
from tests.merge.mergehelpers import TAUS, THETA0, close, merged_w

ZERO_SIGN_TAUS = [[0.5, -0.25, -0.5, -1.0], [-0.5, -0.25, -0.25, 0.5]]
SWITCH_TAU = [0.5, -0.25, 0.125, -1.0, 0.75, -0.5, 0.25, 0.0]


# 11.1 Task arithmetic ------------------------------------------------------------------------------
@pytest.mark.parametrize(("lam", "expected"), [
    (0.5, [1.125, -1.875, 0.125, 0.875, 3.1875, -0.9375]),
    (1.0, [1.25, -1.75, -0.25, 1.75, 3.375, -0.875]),
])
def test_task_arithmetic(lam: float, expected: list[float]) -> None:
    assert close(merged_w("task_arithmetic", **{"lambda": lam}), expected)


def _bn_models() -> tuple[dict, list[dict]]:
    def model(w: list[float], rm: list[float], nbt: int) -> dict[str, torch.Tensor]:
        return {"w": torch.tensor(w), "bn.running_mean": torch.tensor(rm),
                "bn.num_batches_tracked": torch.tensor(nbt, dtype=torch.int64)}

    return model([1.0, -2.0], [0.0, 1.0], 100), [model([1.5, -2.0], [0.5, 1.0], 150),
                                                 model([1.0, -1.0], [0.0, 2.0], 130)]


def test_buffers_like_params_and_integer_buffers_from_the_base() -> None:
    base, fts = _bn_models()
    with pytest.warns(UserWarning, match="num_batches_tracked"):
        out = merge("task_arithmetic", base, fts, lam=0.5).to_dict()
    assert out["w"].tolist() == [1.25, -1.5]
    assert out["bn.running_mean"].tolist() == [0.25, 1.5]
    assert out["bn.num_batches_tracked"].item() == 100 and out["bn.num_batches_tracked"].dtype == torch.int64


def test_buffers_pretrained_policy_is_an_exclude_regex() -> None:
    base, fts = _bn_models()
    with pytest.warns(UserWarning):
        out = merge("task_arithmetic", base, fts, lam=0.5, exclude=r"running_").to_dict()
    assert out["bn.running_mean"].tolist() == [0.0, 1.0]
    assert out["w"].tolist() == [1.25, -1.5]


# 11.2 TIES -----------------------------------------------------------------------------------------
@pytest.mark.parametrize(("params", "expected"), [
    ({}, [1.5, -1.625, -0.5, 1.75 / 3, 3.5, -0.5]),
    ({"disjoint": "sum", "lambda": 0.3}, [1.3, -1.8875, 0.2, 0.525, 3.15, -0.7]),
    ({"disjoint": "max"}, [1.75, -1.625, -0.5, 1.0, 3.5, -0.5]),
])
def test_ties_a_reference_semantics(params: dict, expected: list[float]) -> None:
    assert close(merged_w("ties", k=50, **params), expected)


@pytest.mark.parametrize("rule", ["exact_ge", "exact_count"])
@pytest.mark.parametrize("zero_sign", ["global_majority", "positive"])
def test_ties_b_exact_top_k(rule: str, zero_sign: str) -> None:
    assert close(merged_w("ties", k=50, rule=rule, zero_sign=zero_sign), [1.75, -2.0, -0.5, 0.75, 3.5, -0.5])


@pytest.mark.parametrize(("zero_sign", "expected"), [
    ("global_majority", [-0.5, -0.25, -0.375, -1.0]),
    ("positive", [0.5, -0.25, -0.375, -1.0]),
])
@pytest.mark.parametrize("k", [100, 75])  # 75 keeps all 4 under the k+1 rule
def test_ties_zero_sign_tie_break(zero_sign: str, expected: list[float], k: float) -> None:
    assert close(merged_w("ties", ZERO_SIGN_TAUS, [0.0] * 4, k=k, zero_sign=zero_sign), expected)


# 11.3 Scope ----------------------------------------------------------------------------------------
SCOPE = {"w": torch.tensor([[0.125, 0.25], [0.375, 0.5]]), "b": torch.tensor([0.0625, 0.03125])}


def _scope_merge(method: str, **params: object) -> dict[str, list]:
    base = {k: torch.zeros_like(v) for k, v in SCOPE.items()}
    out = merge(method, base, [SCOPE], **params).to_dict()
    return {k: v.tolist() for k, v in out.items()}


@pytest.mark.parametrize(("method", "params", "expected"), [
    ("sparse", {"scope": "global"}, {"w": [[0, 0.25], [0.375, 0.5]], "b": [0, 0]}),
    ("sparse", {"scope": "tensor"}, {"w": [[0, 0], [0.375, 0.5]], "b": [0.0625, 0]}),
    ("ties", {}, {"w": [[0.125, 0.25], [0.375, 0.5]], "b": [0, 0]}),
    ("localize_stitch", {}, {"w": [[0, 0], [0.375, 0.5]], "b": [0, 0]}),
])
def test_scope_vectors(method: str, params: dict, expected: dict) -> None:
    assert _scope_merge(method, k=50, **params) == expected


# 11.4 DARE with fixed keep-masks ---------------------------------------------------------------------
KEEP = [[1, 0, 1, 1, 0, 1], [0, 1, 1, 0, 1, 1], [1, 1, 0, 1, 1, 0]]


def _dropped() -> list[torch.Tensor]:
    return [steps.drop_and_rescale(torch.tensor(t), torch.tensor(m, dtype=torch.bool), 0.5)
            for t, m in zip(TAUS, KEEP)]


STATS = TensorStats("w", (6,))  # no top-K, no majority sign: what a method gets when it asks for nothing


def test_dare_drop_and_rescale_vector() -> None:
    dropped = _dropped()
    assert dropped[0].tolist() == [1.5, 0, 0, 2.0, 0, 1.0]
    assert dropped[1].tolist() == [0, 0.75, 0.5, 0, 0, -1.75]
    assert dropped[2].tolist() == [0.5, 0.25, 0, 0.5, 1.0, 0]
    no_rescale = steps.drop_and_rescale(torch.tensor(TAUS[0]), torch.tensor(KEEP[0], dtype=torch.bool), 0.5, False)
    assert no_rescale.tolist() == [0.75, 0, 0, 1.0, 0, 0.5]


@pytest.mark.parametrize(("spec", "raw", "expected"), [
    (dare.DARE_TASK_ARITHMETIC, {"lambda": 0.5}, [1.0, 0.5, 0.25, 1.25, 0.5, -0.375]),
    (dare.DARE_LINEAR, {}, [2 / 3, 1 / 3, 1 / 6, 2.5 / 3, 1 / 3, -0.25]),
    (dare.DARE_TIES, {"trim": False, "zero_sign": "positive"}, [1.0, 0.5, 0.5, 1.25, 1.0, -1.75]),
    (dare.DARE_TIES, {"trim": False, "zero_sign": "positive", "disjoint": "sum"}, [2.0, 1.0, 0.5, 2.5, 1.0, -1.75]),
])
def test_dare_combinations(spec: object, raw: dict, expected: list[float]) -> None:
    params = parse_params(spec.params, raw, 3)  # type: ignore[attr-defined]
    merged = spec.combine(torch.tensor(THETA0), _dropped(), (1.0,) * 3, params, STATS)  # type: ignore[attr-defined]
    assert close(merged.tolist(), expected)


def test_dare_theta_vectors() -> None:
    total = torch.stack(_dropped()).sum(0)
    assert close((torch.tensor(THETA0) + 0.5 * total).tolist(), [2.0, -1.5, 0.75, 1.25, 3.5, -1.375])
    average = (torch.tensor(THETA0) + total / 3).tolist()
    assert close(average, [1.666667, -1.666667, 0.666667, 0.833333, 3.333333, -1.25], atol=1e-6)


# 11.5 Localize-and-Stitch and sparse merging ------------------------------------------------------------
def test_localize_stitch_dataless_strict() -> None:
    assert close(merged_w("localize_stitch", k=50), [1.0, -2.0, -0.5, 1.0, 3.0, -1.875])


def test_localize_stitch_exact_ge() -> None:
    tau = [0, 0, -1.0, 0.75, 0.5, 0.125 / 3]
    assert close(merged_w("localize_stitch", k=50, rule="exact_ge"), [a + b for a, b in zip(THETA0, tau)])


def test_dpt_sparse_merging() -> None:
    assert close(merged_w("sparse", k=50), [1.0, -2.0, -0.5, 1.5, 3.5, -0.875])


def test_sparse_overlap_mean_equals_stitching_with_exact_ge() -> None:
    assert close(merged_w("sparse", k=50, overlap="mean"), merged_w("localize_stitch", k=50, rule="exact_ge"))


# 11.6 Bonus vectors ---------------------------------------------------------------------------------
def test_tswitch_binarisation() -> None:
    delta = torch.tensor(SWITCH_TAU)
    out = tswitch_prepare(delta.clone(), TaskTensor("w", 0, (8,), 0), TSwitchParams(drop_ratio=0.5))
    alpha = math.sqrt(1.8125 / 3)
    assert abs(alpha - 0.777282) < 1e-6
    assert close(out.tolist(), [alpha * b for b in [1, 0, 0, -1, 1, 0, 0, 0]])
    kept = steps.trim(delta, torch.tensor([1, 0, 0, 1, 1, 0, 0, 0], dtype=torch.bool))
    sign, scale = steps.binarize(kept)
    assert sign.tolist() == [1, 0, 0, -1, 1, 0, 0, 0] and abs(scale - alpha) < 1e-6


def test_tswitch_merge_of_one_task_is_alpha_times_b() -> None:
    out = merged_w("tswitch", [SWITCH_TAU], [0.0] * 8, drop_ratio=0.5)
    assert close(out, [0.777282 * b for b in [1, 0, 0, -1, 1, 0, 0, 0]])


def test_breadcrumbs_row() -> None:
    params = BreadcrumbsParams(k=50, gamma=25)
    out = breadcrumbs_prepare(torch.tensor(SWITCH_TAU), TaskTensor("w", 0, (8,), 0), params)
    assert out.tolist() == [0.5, -0.25, 0, 0, 0, -0.5, 0.25, 0]
    assert merged_w("breadcrumbs", [SWITCH_TAU], [0.0] * 8, k=50, gamma=25, lam=1.0) == out.tolist()


def test_tall_masks_and_consensus() -> None:
    deltas = [torch.tensor(t) for t in TAUS]
    multi = torch.stack(deltas).sum(0)
    masks = steps.tall_masks(deltas, multi, [0.4] * 3)
    assert [m.int().tolist() for m in masks] == [[1, 1, 0, 1, 0, 1], [1, 1, 0, 0, 0, 1], [1, 1, 1, 0, 1, 1]]
    assert close(steps.trim(multi, masks[0]).tolist(), [0.25, 0.25, 0, 1.75, 0, 0.125])
    assert steps.consensus_mask(masks, 2).int().tolist() == [1, 1, 0, 0, 0, 1]
    tau = [0.25, 0.25, 0, 0, 0, 0.125]
    assert close(merged_w("consensus", k=2), [a + b for a, b in zip(THETA0, tau)])


def test_della_keep_probabilities() -> None:
    row = torch.tensor([0.5, -0.25, 0.125, -1.0, 0.75, -0.375, 0.0625, 0.0])
    probs = steps.della_probabilities(row, 0.5, 0.15)
    expected = [0.564286, 0.478571, 0.435714, 0.65, 0.607143, 0.521429, 0.392857, 0.35]
    assert close(probs.tolist(), expected, atol=1e-6)


def test_ties_is_the_composition_of_the_steps() -> None:
    deltas = [torch.tensor(t) for t in TAUS]
    before = [d.clone() for d in deltas]
    sign = steps.elect_sign(deltas, 1.0)
    expected = steps.disjoint_merge(deltas, [1.0] * 3, sign, "mean")
    params = parse_params(ties.TiesParams, {"zero_sign": "positive", "k": 100}, 3)
    assert torch.equal(ties.ties_combine(None, deltas, (1.0,) * 3, params, STATS), expected)
    assert all(torch.equal(a, b) for a, b in zip(before, deltas))  # a method leaves its inputs alone
