from __future__ import annotations

import re

import pytest
import torch

from mergekit_dpt.errors import DataError, ParameterError
from mergekit_dpt.motion.data.samples import MotionBatch
from mergekit_dpt.motion.metrics import constant_velocity
from mergekit_dpt.motion.model import MotionConfig, UnifiedMotionModel, layer_groups, preset
from tests.motion.builders import cue_batch, line_batch


def encoder_params(model: UnifiedMotionModel) -> int:
    return sum(p.numel() for n, p in model.named_parameters() if not n.startswith(("plan_", "pred_")))


def test_paper_config_is_the_social_transmotion_backbone_plus_decoders() -> None:
    # Social-Transmotion with every cue and 1000 agent slots: 3,089,858 parameters without its unused
    # id_encoder (motion-model.md §1.4); its 258-parameter output head lives in our decoders
    cues = ("box2d", "box3d", "pose2d", "pose3d")
    model = UnifiedMotionModel(preset("paper", cues=cues, max_agents=1000, displacement=False))
    per_layer = sum(p.numel() for p in model.local_former.layers[0].parameters())
    assert per_layer == 329_856
    assert encoder_params(model) == 3_089_858 - 258
    assert model.num_params() == encoder_params(model) + 2 * (2 * per_layer + 2 * 128 + 258)
    assert 2.9e6 < encoder_params(UnifiedMotionModel(preset("paper"))) < 3.0e6  # trajectory only, 64 slots
    with_displacement = UnifiedMotionModel(preset("paper", cues=cues, max_agents=1000))
    assert encoder_params(with_displacement) == encoder_params(model) + 2 * 128


def test_small_config_is_about_0_9m() -> None:
    assert 0.8e6 < UnifiedMotionModel(preset("small")).num_params() < 1.0e6


@pytest.mark.parametrize("name", ["paper", "small", "tiny"])
def test_every_parameter_falls_in_one_named_layer_group(name: str) -> None:
    cfg = preset(name, cues=("box2d", "box3d", "pose2d", "pose3d"))
    model = UnifiedMotionModel(cfg)
    rules = [(g, re.compile(p)) for g, p in layer_groups(cfg)]
    seen: set[str] = set()
    for key in model.state_dict():
        matches = [g for g, rx in rules if rx.search(key)]
        assert len(matches) == 1, (key, matches)
        seen.add(matches[0])
    expected = {"embed", "plan_decoder", "pred_decoder"}
    expected |= {f"L{i}" for i in range(cfg.n_local)} | {f"G{i}" for i in range(cfg.n_global)}
    assert seen == expected
    if name == "paper":
        assert [g for g, _ in layer_groups(cfg)][1:10] == [*(f"L{i}" for i in range(6)), "G0", "G1", "G2"]


def test_state_dict_holds_only_parameters(tiny_cues: UnifiedMotionModel) -> None:
    assert set(tiny_cues.state_dict()) == {n for n, _ in tiny_cues.named_parameters()}


def test_output_shapes(tiny: UnifiedMotionModel) -> None:
    out = tiny(line_batch(B=3, A=5))
    assert out.plan.shape == (3, 12, 2) and out.pred.shape == (3, 4, 12, 2)
    assert torch.isfinite(out.plan).all() and torch.isfinite(out.pred).all()


def test_an_untrained_model_is_the_constant_velocity_baseline() -> None:
    model = UnifiedMotionModel(preset("tiny")).eval()
    batch = line_batch()
    out, cv = model(batch), constant_velocity(batch)
    torch.testing.assert_close(out.plan, cv.plan)
    torch.testing.assert_close(out.pred, cv.pred)


def test_the_future_never_leaks(tiny: UnifiedMotionModel) -> None:
    batch = line_batch()
    changed = batch.traj.clone()
    changed[:, :, 9:] += 5.0
    a, b = tiny(batch), tiny(MotionBatch(changed, batch.valid))
    torch.testing.assert_close(a.plan, b.plan)
    torch.testing.assert_close(a.pred, b.pred)


def pad(batch: MotionBatch, extra: int, fill: float = 7.0) -> MotionBatch:
    B, _, T, _ = batch.traj.shape
    traj = torch.cat([batch.traj, torch.full((B, extra, T, 2), fill)], dim=1)  # garbage in padded slots
    valid = torch.cat([batch.valid, torch.zeros(B, extra, T, dtype=torch.bool)], dim=1)
    cues = {k: torch.cat([v, torch.full((B, extra, *v.shape[2:]), fill)], 1) for k, v in batch.cues.items()}
    cue_valid = {k: torch.cat([v, torch.zeros(B, extra, *v.shape[2:], dtype=torch.bool)], 1)
                 for k, v in batch.cue_valid.items()}
    return MotionBatch(traj, valid, cues, cue_valid)


def test_padding_agents_changes_nothing_for_real_agents(tiny_cues: UnifiedMotionModel) -> None:
    batch = cue_batch(line_batch(B=2, A=3), n_joints=3)
    a, b = tiny_cues(batch), tiny_cues(pad(batch, 4))
    torch.testing.assert_close(a.plan, b.plan, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(a.pred, b.pred[:, :2], atol=1e-5, rtol=1e-5)
    assert (b.pred[:, 2:] == 0).all()


def test_a_sample_with_padding_only_neighbours_gives_no_nan(tiny: UnifiedMotionModel) -> None:
    batch = line_batch(B=2, A=4)
    batch.valid[1, 1:] = False  # the second sample has no neighbour at all
    out = tiny(batch)
    assert torch.isfinite(out.plan).all() and torch.isfinite(out.pred).all()
    assert (out.pred[1] == 0).all()
    solo = tiny(MotionBatch(batch.traj[:, :1], batch.valid[:, :1]))  # A = 1: no neighbour slot at all
    assert solo.pred.shape == (2, 0, 12, 2) and torch.isfinite(solo.plan).all()


def test_a_missing_modality_equals_an_absent_one_whatever_its_values(tiny_cues: UnifiedMotionModel) -> None:
    batch = cue_batch(line_batch())
    missing = MotionBatch(
        batch.traj, batch.valid, {k: v * 100 for k, v in batch.cues.items()},
        {k: torch.zeros_like(v) for k, v in batch.cue_valid.items()},
    )
    absent = MotionBatch(batch.traj, batch.valid)
    a, b = tiny_cues(missing), tiny_cues(absent)
    torch.testing.assert_close(a.plan, b.plan, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(a.pred, b.pred, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(tiny_cues(batch).plan, a.plan)  # valid cues are used


def test_eval_mode_is_deterministic_and_unmasked(tiny_cues: UnifiedMotionModel) -> None:
    batch = cue_batch(line_batch())
    first = tiny_cues(batch, torch.Generator().manual_seed(1)).plan
    torch.testing.assert_close(first, tiny_cues(batch, torch.Generator().manual_seed(2)).plan, atol=0.0, rtol=0.0)


def test_masking_draws_come_from_the_generator() -> None:
    cfg = preset("tiny", dropout=0.0, cues=("pose2d",), n_joints=3)
    torch.manual_seed(0)
    model = UnifiedMotionModel(cfg)
    with torch.no_grad():
        model.plan_decoder.head.weight.normal_(0, 0.5)
    model.train()
    batch = cue_batch(line_batch())
    batch = MotionBatch(batch.traj, batch.valid, {"pose2d": batch.cues["pose2d"]},
                        {"pose2d": batch.cue_valid["pose2d"]})
    runs = [model(batch, torch.Generator().manual_seed(s)).plan for s in (1, 1, 2)]
    torch.testing.assert_close(runs[0], runs[1], atol=0.0, rtol=0.0)
    assert not torch.allclose(runs[0], runs[2])


def test_too_many_agents_is_a_data_error() -> None:
    model = UnifiedMotionModel(preset("tiny", max_agents=3))
    with pytest.raises(DataError, match="3 agent slots"):
        model(line_batch(A=4))


def test_config_validation_and_round_trip() -> None:
    with pytest.raises(ParameterError, match="unknown cue"):
        MotionConfig(cues=("lidar",))
    with pytest.raises(ParameterError, match="unknown model config"):
        preset("huge")
    with pytest.raises(ParameterError, match="unknown MotionConfig key"):
        MotionConfig.from_dict({"n_embd": 32, "n_layers": 3})
    cfg = preset("small", cues=("box2d",))
    assert MotionConfig.from_dict(cfg.to_dict()) == cfg
