"""slerp against the closed form on vectors with known angles (mergekit's rule, colinear fallback)."""

from __future__ import annotations

import math

import pytest
import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge import merge
from mergekit_dpt.merge.methods.slerp import slerp


def _close(a: torch.Tensor, b: list[float]) -> bool:
    return torch.allclose(a.double(), torch.tensor(b, dtype=torch.float64), atol=1e-6, rtol=0)


@pytest.mark.parametrize("t", [0.0, 0.25, 0.5, 0.9, 1.0])
def test_right_angle_follows_the_quarter_circle(t: float) -> None:
    # Omega = pi/2: sin((1-t) Omega)/sin Omega = cos(t pi/2), sin(t Omega)/sin Omega = sin(t pi/2)
    out = slerp(t, torch.tensor([2.0, 0.0, 0.0]), torch.tensor([0.0, 0.0, 3.0]))
    assert _close(out, [2 * math.cos(t * math.pi / 2), 0.0, 3 * math.sin(t * math.pi / 2)])


@pytest.mark.parametrize("t", [0.0, 0.3, 1.0])
def test_sixty_degrees(t: float) -> None:
    v1 = [math.cos(math.pi / 3), math.sin(math.pi / 3)]
    out = slerp(t, torch.tensor([1.0, 0.0]), torch.tensor(v1))
    assert _close(out, [math.cos(t * math.pi / 3), math.sin(t * math.pi / 3)])


def test_endpoints_are_the_inputs() -> None:
    v0, v1 = torch.tensor([0.3, -1.2, 0.8, 0.1]), torch.tensor([-0.5, 0.4, 0.9, -0.7])
    assert torch.equal(slerp(0.0, v0, v1), v0)
    assert torch.allclose(slerp(1.0, v0, v1), v1, atol=1e-6, rtol=0)


@pytest.mark.parametrize(("v1", "why"), [([3.0, 6.0, -9.0], "parallel"), ([-1.0, -2.0, 3.0], "antiparallel"),
                                         ([1.0, 2.0, -2.9], "cos 0.99968 > 0.9995")])
def test_colinear_vectors_fall_back_to_linear(v1: list[float], why: str) -> None:
    v0 = [1.0, 2.0, -3.0]
    cos = sum(a * b for a, b in zip(v0, v1)) / math.dist(v0, [0] * 3) / math.dist(v1, [0] * 3)
    assert abs(cos) > 0.9995, why
    out = slerp(0.3, torch.tensor(v0), torch.tensor(v1))
    assert _close(out, [0.7 * a + 0.3 * b for a, b in zip(v0, v1)])


def test_just_below_the_threshold_is_spherical() -> None:
    v0, v1 = [1.0, 0.0], [math.cos(0.04), math.sin(0.04)]  # cos 0.9992 < 0.9995
    out = slerp(0.5, torch.tensor(v0), torch.tensor(v1))
    assert _close(out, [math.cos(0.02), math.sin(0.02)])
    assert not _close(out, [0.5 * (a + b) for a, b in zip(v0, v1)])


def test_a_zero_vector_is_not_normalised() -> None:
    # |v0| <= 1e-8: dot = 0, Omega = pi/2, so the result is sin(t pi/2) v1 (mergekit's arithmetic)
    out = slerp(0.5, torch.zeros(2), torch.tensor([0.0, 4.0]))
    assert _close(out, [0.0, 4 * math.sin(math.pi / 4)])


def test_engine_slerp_per_tensor_matches_closed_form() -> None:
    base = {"a": torch.tensor([[1.0, 0.0], [0.0, 0.0]]), "b": torch.tensor([1.0, 2.0, -3.0])}
    other = {"a": torch.tensor([[0.0, 1.0], [0.0, 0.0]]), "b": torch.tensor([2.0, 4.0, -6.0])}
    out = merge("slerp", base, [other], t=0.25).to_dict()
    c, s = math.cos(0.25 * math.pi / 2), math.sin(0.25 * math.pi / 2)
    assert _close(out["a"].reshape(-1), [c, s, 0.0, 0.0])
    assert _close(out["b"], [1.25, 2.5, -3.75])  # colinear: linear


def test_slerp_takes_exactly_one_other_model() -> None:
    base = {"a": torch.ones(3)}
    with pytest.raises(ParameterError, match="exactly one other"):
        merge("slerp", base, [base, base], t=0.5)
