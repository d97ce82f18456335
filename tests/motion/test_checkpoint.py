from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from mergekit_dpt.errors import CheckpointError, KeyMismatchError
from mergekit_dpt.groups import GroupRules
from mergekit_dpt.io import open_checkpoint, save_file
from mergekit_dpt.motion import load_model, save_model
from mergekit_dpt.motion.model import UnifiedMotionModel
from mergekit_dpt.provenance import read_provenance
from tests.motion.builders import line_batch


def test_round_trip_rebuilds_the_model_from_the_file(tmp_path: Path, tiny_cues: UnifiedMotionModel) -> None:
    path = save_model(tiny_cues, tmp_path / "m.safetensors", data={"kind": "synthetic"}, stage="test", seed=3)
    model = load_model(path)
    assert model.config == tiny_cues.config and not model.training
    batch = line_batch()
    torch.testing.assert_close(model(batch).plan, tiny_cues(batch).plan, atol=0.0, rtol=0.0)
    with open_checkpoint(path) as ckpt:
        meta = ckpt.metadata()
        assert sorted(ckpt.keys()) == sorted(tiny_cues.state_dict())
    record = read_provenance(meta)
    assert record is not None and record["kind"] == "motion_model" and record["seed"] == 3
    assert record["config"]["cues"] == ["box2d", "pose2d"]
    assert json.loads(meta["mergekit_dpt.motion_data"]) == {"kind": "synthetic"}
    rules = GroupRules.from_metadata(meta)
    assert rules is not None
    groups = {rules.group_of(k) for k in tiny_cues.state_dict()}
    assert groups == {"embed", "L0", "L1", "G0", "plan_decoder", "pred_decoder"}


def test_files_that_are_not_motion_models(tmp_path: Path, tiny: UnifiedMotionModel) -> None:
    other = save_file({"w": torch.zeros(2)}, tmp_path / "other.safetensors")[0]
    with pytest.raises(CheckpointError, match="not a motion-model checkpoint"):
        load_model(other)
    path = save_model(tiny, tmp_path / "m.safetensors")
    with open_checkpoint(path) as ckpt:
        meta = ckpt.metadata()
        tensors = {k: ckpt.get_tensor(k) for k in ckpt.keys() if not k.startswith("pred_decoder.head")}
    save_file(tensors, tmp_path / "cut.safetensors", meta)
    with pytest.raises(KeyMismatchError, match=r"pred_decoder\.head"):
        load_model(tmp_path / "cut.safetensors")
