"""Invariants every method must satisfy, on small random models."""

from __future__ import annotations

import pytest
import torch

from mergekit_dpt.merge import merge, method_names, rowsteps, selection
from tests.merge.mergehelpers import perturb, random_model
from tests.merge.mergehelpers import same as _equal

BASE = random_model(0)
PLAN, PRED = perturb(BASE, 1), perturb(BASE, 2)
HALF = [0.5, 0.5]

# Settings under which a method keeps every entry of a task vector, and weights under which two
# copies of one task vector average to it.
IDENTITY: dict[str, dict] = {
    "linear": {},
    "task_arithmetic": {"weights": HALF},
    "ties": {"k": 100},
    "dare_linear": {"p": 0},
    "dare_task_arithmetic": {"p": 0, "weights": HALF},
    "dare_ties": {"p": 0, "trim": False},
    "sparse": {"k": 100, "weights": HALF},
    "localize_stitch": {"k": 100, "rule": "exact_ge"},
    "breadcrumbs": {"k": 100, "gamma": 0, "lam": 1.0, "weights": HALF},
    "della": {"density": 1.0, "epsilon": 0.0, "lam": 1.0},
    "consensus": {"weights": HALF},
    "nuslerp": {"weights": HALF},
    "multislerp": {"weights": HALF},
    "model_stock": {},
}


def test_every_method_has_an_identity_setting() -> None:
    assert set(IDENTITY) | {"tswitch", "slerp", "passthrough"} == set(method_names())  # slerp: one input


@pytest.mark.parametrize("method", sorted(IDENTITY))
def test_merging_a_fine_tune_with_itself_returns_it(method: str) -> None:
    out = merge(method, BASE, [PLAN, PLAN], **IDENTITY[method]).to_dict()
    assert _equal(out, PLAN, atol=1e-6)
    assert not _equal(out, BASE, atol=1e-3)  # the deltas are not zero: the test can fail


def test_tswitch_of_a_fine_tune_with_itself_is_its_switch() -> None:
    twice = merge("tswitch", BASE, [PLAN, PLAN], weights=HALF).to_dict()
    once = merge("tswitch", BASE, [PLAN]).to_dict()
    assert _equal(twice, once, atol=1e-7) and not _equal(once, BASE, atol=1e-3)


CHUNKED = {"ties": {"k": 20}, "sparse": {"k": 10, "overlap": "mean"}, "dare_ties": {"p": 0.5, "k": 30},
           "localize_stitch": {"k": 5}}


@pytest.mark.parametrize("method", method_names())
def test_the_engine_chunk_size_never_changes_a_result(method: str, monkeypatch: pytest.MonkeyPatch) -> None:
    model = random_model(0, num_layers=2, width=40)  # 800-entry tensors: several chunks of 96
    plan, pred = perturb(model, 1), perturb(model, 2)
    inputs = [plan] if method == "slerp" else [plan, pred]  # slerp interpolates with one other model
    params = {"seed": 5, "weights": [1.0, 0.7][:len(inputs)], **CHUNKED.get(method, {})}
    one_chunk = merge(method, model, inputs, **params).to_dict()
    monkeypatch.setattr(selection, "CHUNK", 96)
    monkeypatch.setattr(rowsteps, "ROW_BLOCK", 96)
    many_chunks = merge(method, model, inputs, **params).to_dict()
    assert _equal(one_chunk, many_chunks)  # bit for bit


@pytest.mark.parametrize("p", [0.3, 0.9])
def test_dare_draws_have_the_right_statistics(p: float) -> None:
    n = 400_000  # more than one engine chunk
    out = merge("dare_task_arithmetic", {"w": torch.zeros(n)}, [{"w": torch.ones(n)}], seed=1, p=p)["w"]
    kept = out != 0
    assert abs(kept.double().mean().item() - (1 - p)) < 4 * ((p * (1 - p) / n) ** 0.5)
    assert torch.allclose(out[kept], torch.tensor(1 / (1 - p)))  # survivors rescaled by 1/(1-p)
    assert abs(out.double().mean().item() - 1) < 0.02  # unbiased


def test_della_draws_have_the_right_statistics() -> None:
    rows, n = 2000, 200  # magnitudes 1..n in every row: rank r keeps with p_r, and E[kept / p_r] = delta
    delta = torch.arange(1, n + 1, dtype=torch.float32).repeat(rows, 1)
    out = merge("della", {"w": torch.zeros(rows, n)}, [{"w": delta}], seed=2, density=0.5, epsilon=0.2,
                lam=1.0)["w"]
    rate = (out != 0).double().mean(0)
    expected = 0.5 - 0.2 + 0.4 * torch.arange(n, dtype=torch.float64) / (n - 1)
    assert (rate - expected).abs().max().item() < 4 * (0.25 / rows) ** 0.5
    assert abs(out.double().mean().item() / delta.double().mean().item() - 1) < 0.01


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


@pytest.mark.parametrize("scope", ["global", "tensor"])
def test_exact_count_ties_do_not_depend_on_the_chunk_size(scope: str, monkeypatch: pytest.MonkeyPatch) -> None:
    model = random_model(0, num_layers=2, width=40)
    tuned = [{k: v + (torch.randint(-3, 4, v.shape, generator=torch.Generator().manual_seed(s)) / 8)
              for k, v in model.items()} for s in (1, 2)]  # many ties at every threshold
    params = {"k": 30, "rule": "exact_count", "scope": scope}
    one_chunk = merge("ties", model, tuned, **params).to_dict()
    monkeypatch.setattr(selection, "CHUNK", 96)
    assert _equal(one_chunk, merge("ties", model, tuned, **params).to_dict())
