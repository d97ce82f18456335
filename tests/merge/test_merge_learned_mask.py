"""Localize-and-Stitch learned masks on a toy problem whose right mask is known."""

from __future__ import annotations

import pytest
import torch

from mergekit_dpt.errors import KeyMismatchError, ParameterError
from mergekit_dpt.merge import merge
from mergekit_dpt.merge.learned_mask import LearnedMaskConfig, initial_scores, learn_mask, score_step

RELEVANT, HARMFUL = [0, 1, 2], [3, 4, 5]


def _toy() -> tuple[torch.nn.Linear, dict, dict, list]:
    """y = x . tau on the relevant coordinates; tau also has large entries that only hurt."""
    d = 12
    model = torch.nn.Linear(d, 1, bias=False)
    tau = torch.zeros(1, d)
    tau[0, RELEVANT] = torch.tensor([0.5, -0.4, 0.3])
    tau[0, HARMFUL] = torch.tensor([2.0, -2.0, 1.5])  # the dataless top-3 picks these
    tau[0, 6:] = 0.01
    target = torch.zeros(1, d)
    target[0, RELEVANT] = tau[0, RELEVANT]
    x = torch.randn(256, d, generator=torch.Generator().manual_seed(1))
    y = x @ target.T
    data = [(x[i : i + 64], y[i : i + 64]) for i in range(0, 256, 64)]
    return model, {"weight": torch.zeros(1, d)}, {"weight": tau}, data


def _loss(forward: object, batch: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    x, y = batch
    return torch.nn.functional.mse_loss(forward(x), y)  # type: ignore[operator]


@pytest.mark.parametrize("config", [LearnedMaskConfig(lr=1e3), LearnedMaskConfig(lr=1e3, l1=0.1, reg="l1")])
def test_the_learned_mask_finds_the_useful_coordinates(config: LearnedMaskConfig) -> None:
    model, base, tau, data = _toy()
    before = model.weight.detach().clone()
    model.train()
    mask = learn_mask(model, base, tau, _loss, data, config=config)["weight"]
    assert mask[0].nonzero().reshape(-1).tolist() == RELEVANT
    assert torch.equal(model.weight.detach(), before) and model.training  # the module is untouched
    dataless = merge("localize_stitch", base, [{"weight": tau["weight"]}], k=25).to_dict()["weight"]
    assert dataless[0].nonzero().reshape(-1).tolist() == HARMFUL[:2]  # top 3 by magnitude, strict >
    learned = merge("localize_stitch", base, [{"weight": tau["weight"]}], masks={"1": {"weight": mask}},
                    localize="mask").to_dict()["weight"]
    assert torch.equal(learned, tau["weight"] * mask)


def test_initial_scores_and_the_update_rule() -> None:
    scores = initial_scores({"a": torch.tensor([0.1, -3.0, 2.0, 0.5])}, 0.5, 5.0)["a"]
    assert scores.tolist() == [-5.0, 5.0, -5.0, -5.0]  # k = 2 strict >: the 2nd largest tie-free drops out
    s = torch.tensor([0.0, 1.0, -1.0])
    sig = torch.sigmoid(s)
    slope = sig * (1 - sig)
    grad = torch.tensor([1.0, -2.0, 0.5])
    assert torch.allclose(score_step(s, grad, 1.0, "reference"), s - grad * slope + torch.tensor([-1, 1, -1]) * slope)
    assert torch.allclose(score_step(s, grad, 1.0, "l1"), s - (grad + 1.0) * slope)


def test_reference_defaults() -> None:
    config = LearnedMaskConfig()
    assert (config.sparsity, config.sigmoid_bias, config.lr, config.l1, config.epochs, config.reg) == \
        (1e-5, 5.0, 1e7, 1.0, 10, "reference")


def test_bad_arguments() -> None:
    model, base, tau, data = _toy()
    with pytest.raises(ParameterError):
        LearnedMaskConfig(reg="l2")
    with pytest.raises(KeyMismatchError):
        learn_mask(model, base, {"other": tau["weight"]}, _loss, data, names=["other"])
    with pytest.raises(ParameterError, match="needs a --mask"):
        merge("localize_stitch", base, [{"weight": tau["weight"]}], localize="mask")
