"""Group rules stored in a checkpoint come from the file: they must not be able to hang the reader."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
import torch

from mergekit_dpt.groups import GROUPS_METADATA_KEY, GroupRules
from mergekit_dpt.io import save_file
from tests.adversarial.contract import cli


@pytest.mark.parametrize("pattern", ["(a+)+$", r"(\w+\s?)*$", "(x|xx)*y", r"(a)\1", "a" * 600])
def test_backtracking_prone_rules_from_metadata_are_ignored_with_a_warning(tmp_path: Path, pattern: str) -> None:
    name = "a" * 40 + "!"  # exponential for (a+)+$ if it were matched
    rules = json.dumps([["evil", pattern], ["rest", "."]])
    path = tmp_path / "m.safetensors"
    save_file({name: torch.ones(2), "b": torch.ones(2)}, path, {GROUPS_METADATA_KEY: rules})
    start = time.monotonic()
    outcome = cli("inspect", path, "--no-tensors")
    assert outcome.exit_code == 0, outcome.stderr
    assert time.monotonic() - start < 30
    assert any("ignoring the layer-group rules" in w for w in outcome.warnings), outcome.stderr


def test_ordinary_stored_rules_are_kept() -> None:
    rules = GroupRules.from_metadata({GROUPS_METADATA_KEY: json.dumps([["L0", r"^encoder\.local\.0\."],
                                                                       ["dec", r"^(plan|pred)_decoder\."]])})
    assert rules is not None and rules.group_of("plan_decoder.w") == "dec"
