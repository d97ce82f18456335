"""nuslerp against the closed form: t = w1 / (w0 + w1), per row or flattened, colinear rows linear."""

from __future__ import annotations

import math

import torch

from mergekit_dpt.merge import merge
from mergekit_dpt.merge.methods.nuslerp import nuslerp, nuslerp_factor


def test_factor_from_the_weights() -> None:
    assert nuslerp_factor([1.0, 3.0]) == 0.75 and nuslerp_factor([1.0, -1.0]) == 0.5


def test_flattened_right_angle() -> None:
    out = nuslerp(0.75, torch.tensor([[2.0, 0.0]]), torch.tensor([[0.0, 3.0]]))
    expected = [2 * math.sin(0.25 * math.pi / 2), 3 * math.sin(0.75 * math.pi / 2)]
    assert torch.allclose(out.reshape(-1).double(), torch.tensor(expected, dtype=torch.float64), atol=1e-6)


def test_rows_are_interpolated_on_their_own_and_colinear_rows_linearly() -> None:
    v0 = torch.tensor([[1.0, 0.0], [1.0, 1.0]])
    v1 = torch.tensor([[0.0, 1.0], [2.0, 2.0]])  # row 0: 90 degrees; row 1: parallel
    out = nuslerp(0.5, v0, v1, flatten=False)
    assert torch.allclose(out[0], torch.tensor([math.sqrt(0.5), math.sqrt(0.5)]), atol=1e-6)
    assert torch.allclose(out[1], torch.tensor([1.5, 1.5]), atol=1e-6)
    cols = nuslerp(0.5, v0.T, v1.T, row_wise=True, flatten=False)  # columns of the transposes: the same
    assert torch.allclose(cols, out.T, atol=1e-6)


def test_engine_with_a_base_interpolates_the_task_vectors() -> None:
    base = {"w": torch.tensor([[1.0, 1.0]])}
    a, b = {"w": torch.tensor([[2.0, 1.0]])}, {"w": torch.tensor([[1.0, 2.0]])}  # task vectors e1, e2
    out = merge("nuslerp", base, [a, b], weights=[1.0, 1.0], space="delta").to_dict()
    assert torch.allclose(out["w"], torch.tensor([[1 + math.sqrt(0.5), 1 + math.sqrt(0.5)]]), atol=1e-6)
