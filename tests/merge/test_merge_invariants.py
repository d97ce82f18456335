"""Invariants every method must satisfy, on small random models."""

from __future__ import annotations

import pytest
import torch

from mergekit_dpt.merge import merge, method_names
from tests.merge.mergehelpers import perturb, random_model

BASE = random_model(0)
PLAN, PRED = perturb(BASE, 1), perturb(BASE, 2)


def _equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], atol: float = 0.0) -> bool:
    return a.keys() == b.keys() and all(torch.allclose(a[k], b[k], atol=atol, rtol=0) for k in a)


@pytest.mark.parametrize("method", method_names())
def test_merging_a_model_with_itself_returns_it(method: str) -> None:
    out = merge(method, BASE, [BASE, BASE]).to_dict()
    assert _equal(out, BASE)


def test_linear_without_base_averages_the_checkpoints() -> None:
    out = merge("linear", None, [PLAN, PRED], weights=[1, 3]).to_dict()
    expected = {k: (PLAN[k] + 3 * PRED[k]) / 4 for k in BASE}
    assert _equal(out, expected, atol=1e-6)
    assert _equal(merge("linear", None, [PLAN]).to_dict(), PLAN)


def test_sparse_at_k_100_is_task_arithmetic_with_lambda_1() -> None:
    sparse = merge("sparse", BASE, [PLAN, PRED], k=100).to_dict()
    ta = merge("task_arithmetic", BASE, [PLAN, PRED], lam=1.0).to_dict()
    assert _equal(sparse, ta)


def test_ties_with_one_task_and_no_trim_is_task_arithmetic() -> None:
    assert _equal(merge("ties", BASE, [PLAN], k=100).to_dict(), merge("task_arithmetic", BASE, [PLAN]).to_dict())


@pytest.mark.parametrize("method", ["dare_linear", "dare_task_arithmetic", "dare_ties", "della"])
def test_random_methods_are_seeded(method: str) -> None:
    params = {"p": 0.5} if method.startswith("dare") else {"density": 0.5, "epsilon": 0.1}
    a = merge(method, BASE, [PLAN, PRED], seed=7, **params).to_dict()
    b = merge(method, BASE, [PLAN, PRED], seed=7, **params).to_dict()
    c = merge(method, BASE, [PLAN, PRED], seed=8, **params).to_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_random_draws_of_a_tensor_do_not_depend_on_the_other_tensors() -> None:
    full = merge("dare_task_arithmetic", BASE, [PLAN, PRED], seed=3, p=0.5).to_dict()
    part = merge("dare_task_arithmetic", BASE, [PLAN, PRED], seed=3, p=0.5, include=r"layers\.1\.").to_dict()
    assert torch.equal(full["layers.1.attn.weight"], part["layers.1.attn.weight"])


def test_global_and_tensor_scope_differ() -> None:
    glob = merge("sparse", BASE, [PLAN, PRED], k=10, scope="global").to_dict()
    tens = merge("sparse", BASE, [PLAN, PRED], k=10, scope="tensor").to_dict()
    assert not _equal(glob, tens)


def test_weights_scale_task_arithmetic() -> None:
    one = merge("task_arithmetic", BASE, [PLAN], lam=0.5).to_dict()
    weighted = merge("task_arithmetic", BASE, [PLAN], weights=[0.5]).to_dict()
    assert _equal(one, weighted, atol=1e-7)


def test_per_task_k_values() -> None:
    a = merge("sparse", BASE, [PLAN, PRED], k=[10, 10]).to_dict()
    b = merge("sparse", BASE, [PLAN, PRED], k="10").to_dict()
    c = merge("sparse", BASE, [PLAN, PRED], k="10,50").to_dict()
    assert _equal(a, b) and not _equal(a, c)
