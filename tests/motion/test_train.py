from __future__ import annotations

from collections.abc import Callable

import pytest
import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.motion.data.samples import MotionLoader
from mergekit_dpt.motion.data.spec import load_splits, parse_data_spec
from mergekit_dpt.motion.metrics import MotionMetrics
from mergekit_dpt.motion.model import UnifiedMotionModel, preset
from mergekit_dpt.motion.train import (
    TrainConfig,
    finetune_steps,
    fit,
    forecaster_params,
    planner_params,
    pretrain_steps,
    val_score,
)


def loaders(n: int = 120) -> tuple[MotionLoader, MotionLoader]:
    splits = load_splits(parse_data_spec(f"synthetic:{n}", max_neighbours=4))
    return (MotionLoader(splits["train"], 32, shuffle=True, rotate=True, seed=0),
            MotionLoader(splits["val"], 32))


def trained(seed: int) -> UnifiedMotionModel:
    torch.manual_seed(seed)
    model = UnifiedMotionModel(preset("tiny"))
    train, val = loaders()
    result = fit(model, pretrain_steps(model), train, val, TrainConfig(epochs=2, lr=1e-3, seed=seed))
    assert len(result.history) == 2 and result.samples_seen == 2 * len(train.samples)
    assert set(result.history[0].losses) == {"planner", "forecaster"}
    return model


def test_pretraining_is_deterministic_by_seed_and_moves_both_decoders() -> None:
    a, b = trained(0), trained(0)
    for (name, p), q in zip(a.named_parameters(), b.parameters()):
        torch.testing.assert_close(p, q, atol=0.0, rtol=0.0, msg=name)
    fresh = UnifiedMotionModel(preset("tiny"))
    assert not torch.equal(a.plan_decoder.head.weight, fresh.plan_decoder.head.weight)
    assert not torch.equal(a.pred_decoder.head.weight, fresh.pred_decoder.head.weight)


def test_parameter_groups_of_the_two_players() -> None:
    model = UnifiedMotionModel(preset("tiny"))
    names = {id(p): n for n, p in model.named_parameters()}
    plan = {names[id(p)] for p in planner_params(model)}
    pred = {names[id(p)] for p in forecaster_params(model)}
    assert not any(n.startswith("pred_decoder.") for n in plan)
    assert not any(n.startswith("plan_decoder.") for n in pred)
    assert {n for n in plan if n.startswith("local_former.")} == {n for n in pred if n.startswith("local_former.")}


def test_finetuning_keeps_the_best_validation_epoch() -> None:
    torch.manual_seed(0)
    model = UnifiedMotionModel(preset("tiny"))
    train, val = loaders()
    result = fit(model, finetune_steps(model, "pred"), train, val, TrainConfig(epochs=3, lr=3e-3),
                 score=val_score("pred"))
    best = result.history[result.best_epoch]
    assert best.score == min(r.score for r in result.history)
    from mergekit_dpt.motion.metrics import evaluate

    assert abs(evaluate(model, val).pred_ade - best.val.pred_ade) < 1e-6


def _scripted(values: list[float]) -> Callable[[MotionMetrics], float]:
    """A validation score that ignores the metrics and returns ``values`` in turn (start first)."""
    it = iter(values)
    return lambda m: next(it)


def _state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in model.state_dict().items()}


def test_early_stopping_keeps_the_starting_weights_when_no_epoch_beats_them() -> None:
    torch.manual_seed(0)
    model = UnifiedMotionModel(preset("tiny"))
    start = _state(model)
    train, val = loaders()
    cfg = TrainConfig.early_stopping(epochs=3, lr=3e-3, patience=0)
    result = fit(model, finetune_steps(model, "pred"), train, val, cfg, score=_scripted([1.0, 1.2, 1.1, 1.3]))
    assert result.kept_start and result.best_epoch == -1 and len(result.history) == 3
    assert result.best is result.start and "kept them" in result.describe()
    for k, v in model.state_dict().items():
        torch.testing.assert_close(v, start[k], atol=0.0, rtol=0.0, msg=k)


def test_early_stopping_stops_after_patience_and_keeps_the_best_epoch() -> None:
    train, val = loaders()
    torch.manual_seed(0)
    model = UnifiedMotionModel(preset("tiny"))
    cfg = TrainConfig.early_stopping(epochs=6, lr=3e-3, patience=2)
    result = fit(model, finetune_steps(model, "pred"), train, val, cfg,
                 score=_scripted([1.0, 1.2, 0.9, 1.0, 0.95, 0.5, 0.1]))
    # epoch 2 (index 1) is best; epochs 3 and 4 do not improve -> stop before epoch 5
    assert result.best_epoch == 1 and len(result.history) == 4 and result.stopped_early
    assert not result.kept_start and "kept epoch 2" in result.describe()
    torch.manual_seed(0)
    twin = UnifiedMotionModel(preset("tiny"))  # an independent run of exactly two epochs, last kept
    fit(twin, finetune_steps(twin, "pred"), train, val, TrainConfig(epochs=2, lr=3e-3, lr_drop_at=1.0, keep_best=False))
    for (k, v), w in zip(model.state_dict().items(), twin.state_dict().values()):
        torch.testing.assert_close(v, w, atol=0.0, rtol=0.0, msg=k)


def test_patience_must_not_be_negative() -> None:
    with pytest.raises(ParameterError, match="patience"):
        TrainConfig(patience=-1)
