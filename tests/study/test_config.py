"""StudyConfig: sizes per mode, validation at the boundary, JSON round trip."""

from __future__ import annotations

import pytest

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.study import StudyConfig
from mergekit_dpt.study.config import MODE_SIZES, MODES


def test_modes_apply_their_sizes_and_changes() -> None:
    quick = StudyConfig.for_mode("quick")
    assert quick.mode == "quick" and quick.n_samples == MODE_SIZES["quick"]["n_samples"]
    assert StudyConfig.for_mode("default", seed=3).seed == 3
    eth = StudyConfig.for_mode("eth_ucy", data="eth_ucy:/x")
    assert eth.stride == MODE_SIZES["eth_ucy"]["stride"] and eth.data == "eth_ucy:/x"
    assert set(MODE_SIZES) == set(MODES)


def test_round_trip_and_changes() -> None:
    cfg = StudyConfig.for_mode("quick")
    assert StudyConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.with_changes(sm_k=2.0).sm_k == 2.0 and cfg.sm_k == 1.0


@pytest.mark.parametrize(
    ("changes", "field"),
    [({"sm_k": 0}, "sm_k"), ({"ties_k": 120}, "ties_k"), ({"model": "huge"}, "model"),
     ({"forecaster_term": "nice"}, "forecaster_term"), ({"dpt_epochs": 1}, "dpt_epochs"),
     ({"pretrain_epochs": 0}, "pretrain_epochs"), ({"group_k": (33.0,)}, "group_k"),
     ({"data": "jrdb:/x"}, "data"), ({"forced_overlap": 1.0}, "forced_overlap")],
)
def test_bad_values_name_the_field(changes: dict[str, object], field: str) -> None:
    with pytest.raises(ParameterError, match=field):
        StudyConfig.for_mode("quick", **changes)


def test_unknown_field_and_mode() -> None:
    with pytest.raises(ParameterError, match=r"unknown StudyConfig field.*spm_k"):
        StudyConfig.for_mode("quick", spm_k=1.0)
    with pytest.raises(ParameterError, match="unknown study mode"):
        StudyConfig.for_mode("fast")
    with pytest.raises(ParameterError, match="allocation"):
        StudyConfig.for_mode("quick", allocation="50-50")


def test_game_follows_the_config() -> None:
    cfg = StudyConfig.for_mode("quick", forecaster_term="paper", forecaster_lambda=0.01)
    game = cfg.game()
    assert game.forecaster_term == "paper" and game.lam_forecaster == 0.01 and game.lam == cfg.lambda_col
    assert "paper, lambda 0.01" in cfg.describe_game()
    assert "none" in StudyConfig.for_mode("quick", forecaster_term="none").describe_game()
