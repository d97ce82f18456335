"""multislerp against a closed form in the plane: the result's angle is phi + sum_i w_i sin(alpha_i - phi)."""

from __future__ import annotations

import math

import pytest
import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge import merge
from mergekit_dpt.merge.methods.multislerp import multislerp


@pytest.mark.parametrize("w", [(0.5, 0.5), (0.75, 0.25), (3.0, 1.0)])
def test_two_vectors_in_the_plane(w: tuple[float, float]) -> None:
    angles, norms = (0.0, math.pi / 2), (2.0, 1.0)
    ws = [x / sum(w) for x in w]
    mean = [sum(wi * math.cos(a) for wi, a in zip(ws, angles)), sum(wi * math.sin(a) for wi, a in zip(ws, angles))]
    phi = math.atan2(mean[1], mean[0])
    # the tangent of u_i at m is sin(alpha_i - phi) m_perp; the exponential map turns m by their weighted sum
    angle = phi + sum(wi * math.sin(a - phi) for wi, a in zip(ws, angles))
    length = sum(wi * n for wi, n in zip(ws, norms))
    vectors = [torch.tensor([n * math.cos(a), n * math.sin(a)]) for n, a in zip(norms, angles)]
    out = multislerp(vectors, list(w))
    assert torch.allclose(out.double(), torch.tensor([length * math.cos(angle), length * math.sin(angle)],
                                                     dtype=torch.float64), atol=1e-6)


def test_antipodal_pair_falls_back_to_the_weighted_sum_and_three_are_refused() -> None:
    v = torch.tensor([1.0, 2.0])
    assert torch.allclose(multislerp([v, -v], [1.0, 1.0]), torch.zeros(2), atol=1e-7)
    with pytest.raises(ParameterError, match="zero"):
        multislerp([v, -v, v * 0], [1.0, 1.0, 1.0])


def test_engine_without_a_base_interpolates_the_checkpoints() -> None:
    a, b = {"w": torch.tensor([1.0, 0.0])}, {"w": torch.tensor([0.0, 1.0])}
    out = merge("multislerp", None, [a, b], weights=[1.0, 1.0], space="model").to_dict()
    assert torch.allclose(out["w"], torch.tensor([math.sqrt(0.5), math.sqrt(0.5)]), atol=1e-6)
