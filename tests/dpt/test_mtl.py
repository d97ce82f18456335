"""PCGrad and CAGrad against the two-task test vectors of merge-methods.md §11.6; joint MTL training."""

from __future__ import annotations

import pytest
import torch

from mergekit_dpt.dpt.mtl import CAGrad, MeanGrad, PCGrad, SumGrad, cagrad, mtl_train, pcgrad
from mergekit_dpt.errors import ParameterError
from tests.dpt.dpthelpers import TASKS2, TinyNet, make_batches


def g(*values: float) -> dict[str, torch.Tensor]:
    """A two-coordinate gradient split over two tensors (inner products must sum across tensors)."""
    return {"x": torch.tensor([float(values[0])]), "y": torch.tensor([float(values[1])])}


def flat(grad: dict[str, torch.Tensor]) -> list[float]:
    return [float(grad["x"][0]), float(grad["y"][0])]


@pytest.mark.parametrize(
    ("g1", "g2", "reduction", "expected"),
    [
        ((1, 0), (-1, 1), "sum", [0.5, 1.5]),
        ((1, 0), (-1, 1), "mean", [0.25, 0.75]),
        ((1, 0), (-0.5, 1), "sum", [0.8, 1.4]),
        ((1, 0), (1, 1), "sum", [2.0, 1.0]),
    ],
)
def test_pcgrad_vectors(g1: tuple, g2: tuple, reduction: str, expected: list[float]) -> None:
    assert flat(pcgrad([g(*g1), g(*g2)], reduction)) == pytest.approx(expected, abs=1e-6)
    assert flat(PCGrad(reduction)([g(*g1), g(*g2)])) == pytest.approx(expected, abs=1e-6)


@pytest.mark.parametrize(
    ("g1", "g2", "c", "rescale", "expected"),
    [
        ((1, 0), (0, 1), 0.5, 0, [0.75, 0.75]),
        ((1, 0), (0, 1), 0.5, 1, [0.6, 0.6]),
        ((1, 0), (-0.5, 1), 0.5, 0, [0.457889, 0.686834]),
        ((1, 0), (-0.5, 1), 0.5, 1, [0.366312, 0.549467]),
        ((1, 0), (-0.5, 1), 0.4, 1, [0.366908, 0.550362]),
        ((1, 0), (-1, 1), 0.5, 0, [0.25, 0.5]),
        ((1, 0), (-1, 1), 0.5, 1, [0.2, 0.4]),
    ],
)
def test_cagrad_vectors(g1: tuple, g2: tuple, c: float, rescale: int, expected: list[float]) -> None:
    assert flat(cagrad([g(*g1), g(*g2)], c, rescale)) == pytest.approx(expected, abs=1e-4)


def test_cagrad_scales_and_edge_cases() -> None:
    pair = [g(1, 0), g(-0.5, 1)]
    assert flat(cagrad(pair, c=0)) == pytest.approx([0.25, 0.5])  # c = 0: the mean gradient
    assert flat(CAGrad(0.5, 0, scale_by_tasks=True)(pair)) == pytest.approx([0.915778, 1.373668], abs=2e-4)
    three = [g(1, 0), g(0, 1), g(-0.5, 0.5)]
    out = flat(cagrad(three, c=0.0))
    assert out == pytest.approx([1 / 6, 0.5])
    conflict = flat(cagrad(three, c=0.5, rescale=0))
    gains = [conflict[0] * a + conflict[1] * b for a, b in ((1, 0), (0, 1), (-0.5, 0.5))]
    assert min(gains) > -1e-6  # conflict-averse: no task's loss increases to first order
    with pytest.raises(ParameterError):
        cagrad(pair, rescale=3)
    with pytest.raises(ParameterError):
        pcgrad(pair, "max")


def test_sum_and_mean_combiners() -> None:
    pair = [g(1, 2), g(3, -4)]
    assert flat(SumGrad()(pair)) == [4.0, -2.0] and flat(MeanGrad()(pair)) == [2.0, -1.0]


@pytest.mark.parametrize("combiner", [SumGrad(), PCGrad(), CAGrad()], ids=["sum", "pcgrad", "cagrad"])
def test_joint_training_with_combiners_reduces_both_losses(combiner: object) -> None:
    model = TinyNet()
    result = mtl_train(model, TASKS2, make_batches(), combiner=combiner, epochs=10, lr=1e-2)  # type: ignore[arg-type]
    first, last = result.losses[0], result.losses[-1]
    assert last["a"] < first["a"] and last["b"] < first["b"]
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), TinyNet().state_dict().values()))
