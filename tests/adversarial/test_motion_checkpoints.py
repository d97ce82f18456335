"""``dptmerge motion evaluate / finetune / dpt`` given a file that is no (usable) motion model: one ``Error:``
line naming the file and what is wrong, before any data are built; nothing written."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from mergekit_dpt.errors import CheckpointError
from mergekit_dpt.motion.checkpoint import CONFIG_KEY, DATA_KEY, load_model, save_model
from mergekit_dpt.motion.data.spec import parse_data_spec
from mergekit_dpt.motion.model import UnifiedMotionModel, preset, weight_count
from mergekit_dpt.motion.pipeline import spec_of
from tests.adversarial.contract import assert_nothing_written, assert_user_error, cli, sha256_of
from tests.helpers import one_torch_thread  # noqa: F401  (autouse)
from tests.motion.builders import randomised

DATA = ("--data", "synthetic:100", "--no-cache")


@pytest.fixture
def good(tmp_path: Path) -> Path:
    path = tmp_path / "base.safetensors"
    save_model(randomised(preset("tiny")), path, data=parse_data_spec("synthetic:100").to_dict())
    return path


def _parts(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    with safe_open(path, "pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, dict(f.metadata())


def _variant(good: Path, name: str, tensors: dict[str, torch.Tensor] | None = None, **meta: str | None) -> Path:
    """A copy of ``good`` with some tensors and metadata entries replaced (``None`` removes an entry)."""
    t, m = _parts(good)
    m = {k: v for k, v in {**m, **meta}.items() if v is not None}
    path = good.with_name(name)
    save_file(tensors if tensors is not None else t, path, m)
    return path


def _commands(model: Path, out: Path) -> dict[str, tuple[object, ...]]:
    return {
        "evaluate": ("motion", "evaluate", model, *DATA),
        "finetune": ("motion", "finetune", "--task", "pred", "--base", model, "-o", out, "--epochs", "1", *DATA),
        "dpt": ("motion", "dpt", "--base", model, "-o", out.with_suffix(""), "--epochs", "1", *DATA),
    }


BAD_CONFIG = {  # the motion config metadata -> what the error says
    "not JSON": ("{n_embd: 32", "no valid motion config"),
    "a JSON list": ("[]", "a MotionConfig is a JSON object"),
    "an unknown key": ('{"n_embd": 32, "n_layers": 3}', "unknown MotionConfig key(s) ['n_layers']"),
    "a float width": ('{"n_embd": 32.0, "n_head": 2}', "n_embd=32.0"),
    "a string width": ('{"n_embd": "wide"}', "n_embd='wide'"),
    "a negative width": ('{"n_embd": -4, "n_head": 2}', "must be positive"),
    "a huge width": ('{"n_embd": 65536, "n_head": 2, "n_ff": 65536}', "but the file holds 44,500"),  # 1.3 TB
}


@pytest.mark.parametrize("command", ["evaluate", "finetune", "dpt"])
@pytest.mark.parametrize("case", BAD_CONFIG, ids=list(BAD_CONFIG))
def test_a_bad_motion_config_is_one_error_naming_the_file(good: Path, tmp_path: Path, case: str,
                                                          command: str) -> None:
    raw, named = BAD_CONFIG[case]
    bad = _variant(good, "bad.safetensors", **{CONFIG_KEY: raw})
    before = sha256_of([bad])
    out = tmp_path / "out.safetensors"
    assert_user_error(cli(*_commands(bad, out)[command]), bad, named)  # a huge config allocates nothing
    assert sha256_of([bad]) == before
    assert_nothing_written(out)
    assert not out.with_suffix("").exists()


@pytest.mark.parametrize("command", ["evaluate", "finetune", "dpt"])
def test_a_safetensors_file_that_is_no_motion_model(tmp_path: Path, command: str) -> None:
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(3)}, foreign, {"format": "pt"})
    out = tmp_path / "out.safetensors"
    assert_user_error(cli(*_commands(foreign, out)[command]), foreign, "not a motion-model checkpoint")
    assert_nothing_written(out)


@pytest.mark.parametrize("content", [b"", os.urandom(4096), b'\x10\x00\x00\x00\x00\x00\x00\x00{"a": '],
                         ids=["empty", "random", "truncated-header"])
def test_files_that_are_no_safetensors(tmp_path: Path, content: bytes) -> None:
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(content)
    out = tmp_path / "out.safetensors"
    for command in _commands(bad, out).values():
        assert_user_error(cli(*command), bad)
    assert_nothing_written(out)


def test_the_default_data_of_a_non_motion_file_is_not_the_question(tmp_path: Path) -> None:
    """Without --data the spec comes from the model; a foreign file must say it is no motion model."""
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(3)}, foreign)
    assert_user_error(cli("motion", "evaluate", foreign, "--no-cache"), foreign, "not a motion-model checkpoint")
    assert_user_error(cli("motion", "finetune", "--task", "plan", "--base", foreign, "-o", tmp_path / "o.safetensors",
                          "--no-cache"), foreign, "not a motion-model checkpoint")


@pytest.mark.parametrize(("raw", "named"), [
    ("{oops", "'mergekit_dpt.motion_data' metadata is not JSON"),
    ('["synthetic"]', "no data spec"),
    ('{"kind": "carla"}', "data kind 'carla'"),
    ('{"kind": "synthetic", "n": "many"}', "data field 'n' is 'many'"),
    ('{"kind": "synthetic", "n": 5}', "n >= 10"),
])
def test_corrupt_recorded_training_data(good: Path, tmp_path: Path, raw: str, named: str) -> None:
    bad = _variant(good, "bad.safetensors", **{DATA_KEY: raw})
    out = tmp_path / "out.safetensors"
    assert_user_error(cli("motion", "evaluate", bad, "--no-cache"), bad, named, "pass --data")
    assert_user_error(cli("motion", "finetune", "--task", "pred", "--base", bad, "-o", out, "--no-cache"), bad,
                      named)
    assert_nothing_written(out)
    assert cli("motion", "evaluate", bad, *DATA).exit_code == 0  # --data overrides what the file records


def test_a_model_without_recorded_data_asks_for_data(good: Path) -> None:
    bare = _variant(good, "bare.safetensors", **{DATA_KEY: None})
    assert_user_error(cli("motion", "evaluate", bare, "--no-cache"), bare, "records no training data; pass --data")


def test_tensors_that_do_not_fit_the_config(good: Path, tmp_path: Path) -> None:
    tensors, _ = _parts(good)
    name = next(k for k in tensors if k.endswith("attn.c_attn.weight"))
    missing = _variant(good, "missing.safetensors", {k: v for k, v in tensors.items() if k != name})
    assert_user_error(cli("motion", "evaluate", missing, *DATA), missing, "missing", name)
    shaped = _variant(good, "shaped.safetensors", {**tensors, name: tensors[name][:-1]})
    assert_user_error(cli("motion", "evaluate", shaped, *DATA), shaped, name, "its motion config needs")
    nan = _variant(good, "nan.safetensors", {**tensors, name: torch.full_like(tensors[name], float("nan"))})
    assert_user_error(cli("motion", "evaluate", nan, *DATA), nan, name, "NaN or Inf")
    ints = _variant(good, "ints.safetensors", {**tensors, name: tensors[name].to(torch.int32)})
    assert_user_error(cli("motion", "evaluate", ints, *DATA), ints, name, "torch.int32")


def test_evaluate_checks_every_model_before_the_data(good: Path, tmp_path: Path) -> None:
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(3)}, foreign)
    outcome = cli("motion", "evaluate", good, foreign, "--data", f"eth_ucy:{tmp_path}/no-data", "--fold", "hotel")
    assert_user_error(outcome, tmp_path / "no-data", "not found")  # the spec is parsed first: a usage matter
    outcome = cli("motion", "evaluate", good, foreign, "--data", "synthetic:n=100,peds=400", "--no-cache")
    assert_user_error(outcome, foreign, "not a motion-model checkpoint")  # not the data's "room too small"


def test_the_good_model_loads_and_evaluates(good: Path) -> None:
    assert load_model(good).config == preset("tiny")
    assert spec_of(good).n == 100
    outcome = cli("motion", "evaluate", good, *DATA, "--json")
    assert outcome.exit_code == 0, outcome.stderr
    assert [r["model"] for r in json.loads(outcome.stdout)["rows"]] == [str(good), "constant velocity"]
    with pytest.raises(CheckpointError, match="no valid motion config"):
        load_model(_variant(good, "bad.safetensors", **{CONFIG_KEY: "{"}))


@pytest.mark.parametrize("name", ["tiny", "small", "paper"])
@pytest.mark.parametrize("cues", [(), ("box3d", "box2d", "pose3d", "pose2d")], ids=["no-cues", "jta-cues"])
def test_the_size_guard_is_a_tight_lower_bound(name: str, cues: tuple[str, ...]) -> None:
    """load_model refuses a config needing more weights than the file holds: never a real model's own."""
    cfg = preset(name, cues=cues)
    n = UnifiedMotionModel(cfg).num_params()
    assert 0.95 * n <= weight_count(cfg) <= n
