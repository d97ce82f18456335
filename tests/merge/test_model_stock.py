"""model_stock against the closed form t = N cos / (1 + (N - 1) cos) on task vectors of known angles."""

from __future__ import annotations

import math

import pytest
import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge import merge


def test_two_task_vectors_at_sixty_degrees() -> None:
    base = {"w": torch.tensor([1.0, -1.0, 0.5])}
    d1, d2 = torch.tensor([2.0, 0.0, 0.0]), torch.tensor([0.5, math.sqrt(3) / 2, 0.0])  # cos = 0.5
    out = merge("model_stock", base, [{"w": base["w"] + d1}, {"w": base["w"] + d2}]).to_dict()
    t = 2 * 0.5 / (1 + 0.5)
    assert torch.allclose(out["w"], base["w"] + t * (d1 + d2) / 2, atol=1e-6)


def test_three_models_average_the_pairwise_cosines_and_filter_wise_uses_rows() -> None:
    base = {"w": torch.zeros(2, 2)}
    rows = [torch.tensor([[1.0, 0.0], [1.0, 0.0]]), torch.tensor([[0.0, 1.0], [1.0, 0.0]]),
            torch.tensor([[1.0, 1.0], [2.0, 0.0]])]
    fts = [{"w": r} for r in rows]
    out = merge("model_stock", base, fts, filter_wise=True).to_dict()["w"]
    cos0 = (0.0 + math.sqrt(0.5) + math.sqrt(0.5)) / 3  # row 0: pairs (e1,e2), (e1,d), (e2,d)
    t0, t1 = 3 * cos0 / (1 + 2 * cos0), 1.0  # row 1: all parallel, cos 1
    assert torch.allclose(out[0], t0 * sum(r[0] for r in rows) / 3, atol=1e-6)
    assert torch.allclose(out[1], t1 * sum(r[1] for r in rows) / 3, atol=1e-6)


def test_needs_two_models() -> None:
    base = {"w": torch.zeros(2)}
    with pytest.raises(ParameterError, match="at least two"):
        merge("model_stock", base, [{"w": torch.ones(2)}])


def test_a_vanishing_denominator_gives_the_base() -> None:
    # two antiparallel task vectors: cos = -1, 1 + (N - 1) cos = 0, so t = 0 as mergekit 0.1.5
    base = {"w": torch.tensor([1.0, 2.0])}
    out = merge("model_stock", base, [{"w": torch.tensor([2.0, 2.0])}, {"w": torch.tensor([0.0, 2.0])}])["w"]
    assert torch.equal(out, base["w"])
