"""Never write a checkpoint that is silently not what was asked for (issue 10, cases 3, 4, 11 and 12).

Overflow in a method's arithmetic or in the cast to the output dtype, tensors that ``--allow-missing``
drops or copies, an input given twice, a K that keeps nothing, malformed lists, and the warnings'
format and the provenance's command line.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from mergekit_dpt.errors import NonFiniteError
from mergekit_dpt.io import open_checkpoint, save_file
from mergekit_dpt.merge import merge
from mergekit_dpt.provenance import METADATA_KEY
from tests.adversarial.contract import (
    assert_no_traceback,
    assert_user_error,
    cli,
    cli_process,
    sha256_of,
    temp_leftovers,
)


def record_of(path: Path) -> dict:
    with open_checkpoint(path) as ckpt:
        return json.loads(ckpt.metadata()[METADATA_KEY])


@pytest.mark.parametrize("lam", ["1e308", "1e39"])
def test_overflow_in_the_methods_arithmetic_is_refused(trio: tuple[Path, Path, Path], tmp_path: Path,
                                                       lam: str) -> None:
    base, plan, pred = trio
    out = tmp_path / "m.safetensors"
    before = sha256_of(trio)
    line = assert_user_error(cli("merge", "-m", "task_arithmetic", "--lambda", lam, "--base", base, plan, pred,
                                 "-o", out), "'head.w'", "of 64 values", "arithmetic", "--allow-nonfinite")
    assert "64 of 64" in line
    assert not out.exists() and temp_leftovers(tmp_path) == [] and sha256_of(trio) == before


def test_allow_nonfinite_writes_with_counts(trio: tuple[Path, Path, Path], tmp_path: Path) -> None:
    base, plan, pred = trio
    out = tmp_path / "m.safetensors"
    outcome = cli("merge", "-m", "task_arithmetic", "--lambda", "1e39", "--allow-nonfinite", "--base", base, plan,
                  pred, "-o", out)
    assert outcome.exit_code == 0, outcome.stderr
    assert_no_traceback(outcome)
    (warning,) = outcome.warnings
    assert "832 NaN/Inf values in 4 tensor(s)" in warning and "'head.w' 64 of 64" in warning
    nonfinite = record_of(out)["nonfinite"]
    assert nonfinite["head.w"]["nonfinite"] == 64 and "arithmetic" in nonfinite["head.w"]["cause"]
    with open_checkpoint(out) as ckpt:
        assert not bool(torch.isfinite(ckpt.get_tensor("head.w")).any())


def big_values(tmp_path: Path) -> tuple[Path, Path]:
    gen = torch.Generator().manual_seed(0)
    base = {"w": 1e5 * torch.randn(64, 64, generator=gen)}
    save_file(base, tmp_path / "b.safetensors")
    save_file({"w": base["w"] * 1.01}, tmp_path / "f.safetensors")
    return tmp_path / "b.safetensors", tmp_path / "f.safetensors"


def test_overflow_in_the_cast_to_the_output_dtype_is_refused(tmp_path: Path) -> None:
    base, ft = big_values(tmp_path)
    out = tmp_path / "m.safetensors"
    merged = open_checkpoint(ft).get_tensor("w")  # base + (ft - base), in float32
    expected = int(merged.to(torch.float16).isinf().sum())
    assert expected > 1000 and merged.isfinite().all()
    line = assert_user_error(cli("merge", "-m", "task_arithmetic", "--dtype", "float16", "--base", base, ft,
                                 "-o", out), "'w'", "cast from float32 to float16", "--dtype")
    assert f"{expected:,} of 4,096" in line
    assert not out.exists()
    outcome = cli("merge", "-m", "task_arithmetic", "--dtype", "float16", "--allow-nonfinite", "--base", base, ft,
                  "-o", out)
    assert outcome.exit_code == 0 and f"'w' {expected:,} of 4,096" in outcome.warnings[0]
    assert "cast" in record_of(out)["nonfinite"]["w"]["cause"]


def test_extract_refuses_a_cast_that_overflows(tmp_path: Path) -> None:
    gen = torch.Generator().manual_seed(0)
    save_file({"w": torch.zeros(8)}, tmp_path / "b.safetensors")
    save_file({"w": 1e6 * torch.randn(8, generator=gen)}, tmp_path / "f.safetensors")
    out = tmp_path / "tau.safetensors"
    assert_user_error(cli("extract", "--base", tmp_path / "b.safetensors", tmp_path / "f.safetensors", "-o", out,
                          "--dtype", "float16"), "'w'", "float16", "--allow-nonfinite")
    assert not out.exists()
    outcome = cli("extract", "--base", tmp_path / "b.safetensors", tmp_path / "f.safetensors", "-o", out,
                  "--dtype", "float16", "--allow-nonfinite")
    assert outcome.exit_code == 0 and "overflowed to Inf" in outcome.warnings[0]
    assert record_of(out)["nonfinite"] == {"w": 8}


def test_nonfinite_inputs_are_refused_with_advice_and_merged_when_allowed(trio: tuple[Path, Path, Path],
                                                                          tmp_path: Path) -> None:
    base, plan, _ = trio
    with open_checkpoint(plan) as ckpt:
        bad = {k: ckpt.get_tensor(k) for k in ckpt.keys()}
    bad["head.w"][0, 0] = float("nan")
    save_file(bad, tmp_path / "nan.safetensors")
    assert_user_error(cli("merge", "-m", "task_arithmetic", "--base", base, tmp_path / "nan.safetensors",
                          "-o", tmp_path / "m.safetensors"), "'head.w'", "--allow-nonfinite")
    with pytest.raises(NonFiniteError):
        merge("task_arithmetic", base, [tmp_path / "nan.safetensors"])["head.w"]
    merged = merge("task_arithmetic", base, [tmp_path / "nan.safetensors"], allow_nonfinite=True)["head.w"]
    assert int(merged.isnan().sum()) == 1


def test_allow_missing_names_every_tensor_it_leaves_out_or_copies(trio: tuple[Path, Path, Path],
                                                                  tmp_path: Path) -> None:
    base, plan, pred = trio
    with open_checkpoint(plan) as ckpt:
        tensors = {k: ckpt.get_tensor(k) for k in ckpt.keys()}
    save_file({**tensors, "extra.weight": torch.ones(3)}, tmp_path / "extra.safetensors")
    save_file({k: v for k, v in tensors.items() if k != "head.w"}, tmp_path / "lacking.safetensors")
    out = tmp_path / "m.safetensors"
    assert_user_error(cli("merge", "-m", "task_arithmetic", "--base", base, tmp_path / "extra.safetensors", pred,
                          "-o", out), "extra.weight", "--allow-missing")
    outcome = cli("merge", "-m", "task_arithmetic", "--allow-missing", "--base", base,
                  tmp_path / "extra.safetensors", tmp_path / "lacking.safetensors", "-o", out)
    assert outcome.exit_code == 0, outcome.stderr
    text = "\n".join(outcome.warnings)
    assert "left out 1 tensor(s)" in text and "'extra.weight' (in " in text and "extra.safetensors" in text
    assert "copied 1 tensor(s)" in text and "head.w" in text
    record = record_of(out)
    assert record["left_out"] == {"extra.weight": [str(tmp_path / "extra.safetensors")]}
    assert record["copied_from_base"]["missing"] == ["head.w"]
    outcome = cli("extract", "--allow-missing", "--base", base, tmp_path / "extra.safetensors",
                  "-o", tmp_path / "tau.safetensors")
    assert outcome.exit_code == 0 and "extra.weight" in outcome.warnings[0]
    assert "extra.weight" in record_of(tmp_path / "tau.safetensors")["skipped"]


def test_the_same_input_twice_is_a_warning(trio: tuple[Path, Path, Path], tmp_path: Path) -> None:
    base, plan, _ = trio
    outcome = cli("merge", "-m", "task_arithmetic", "--base", base, plan, plan.parent / "." / plan.name,
                  "-o", tmp_path / "m.safetensors")
    assert outcome.exit_code == 0
    assert any("given twice" in w and "counts twice" in w for w in outcome.warnings), outcome.stderr


def test_a_k_that_keeps_nothing_is_a_warning(trio: tuple[Path, Path, Path], tmp_path: Path) -> None:
    base, plan, pred = trio
    outcome = cli("merge", "-m", "sparse", "--k", "1e-9", "--base", base, plan, pred, "-o", tmp_path / "m.safetensors")
    assert outcome.exit_code == 0
    assert len([w for w in outcome.warnings if "keeps no coordinate" in w]) == 2, outcome.stderr


@pytest.mark.parametrize("command", ["merge", "analyze"])
def test_an_empty_item_in_a_list_is_refused(trio: tuple[Path, Path, Path], tmp_path: Path, command: str) -> None:
    base, plan, pred = trio
    args = ["--k", "1,,10", "--base", base, plan, pred]
    if command == "merge":
        args += ["-m", "sparse", "-o", tmp_path / "m.safetensors"]
    assert_user_error(cli(command, *args), "1,,10")
    assert_user_error(cli("merge", "-m", "sparse", "--k", "auto", "--score", "motion", "--k-candidates", "1,",
                          "--base", base, plan, pred, "-o", tmp_path / "m.safetensors"), "'1,'")


def test_warnings_are_one_clean_line_in_a_real_process(trio: tuple[Path, Path, Path], tmp_path: Path) -> None:
    base, plan, _ = trio
    with open_checkpoint(base) as ckpt:
        tensors = {k: ckpt.get_tensor(k) for k in ckpt.keys()}
    save_file({**tensors, "steps": torch.tensor([1])}, tmp_path / "b.safetensors")
    with open_checkpoint(plan) as ckpt:
        save_file({**{k: ckpt.get_tensor(k) for k in ckpt.keys()}, "steps": torch.tensor([2])},
                  tmp_path / "f.safetensors")
    outcome = cli_process("merge", "-m", "task_arithmetic", "--base", tmp_path / "b.safetensors",
                          tmp_path / "f.safetensors", "-o", tmp_path / "m.safetensors")
    assert outcome.exit_code == 0, outcome.stderr
    assert_no_traceback(outcome)
    (warning,) = [line for line in outcome.stderr.splitlines() if line.strip()]
    assert warning.startswith("Warning: integer/bool tensors differ") and "'steps'" in warning
    assert ".py:" not in outcome.stderr


def test_provenance_keeps_the_command_without_the_tools_path(trio: tuple[Path, Path, Path], tmp_path: Path) -> None:
    base, plan, _ = trio
    out = tmp_path / "m.safetensors"
    outcome = cli_process("merge", "-m", "task_arithmetic", "--base", base, plan, "-o", out)
    assert outcome.exit_code == 0, outcome.stderr
    record = record_of(out)
    assert record["command"].startswith("dptmerge merge -m task_arithmetic")
    assert record["method"] == "task_arithmetic" and record["inputs"][0]["fingerprint"]
