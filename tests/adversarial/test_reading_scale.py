"""Headers built to exhaust: deep nesting (a RecursionError before), and 100,000 zero-size tensors
(minutes, gigabytes and megabytes of output before). Reading stays linear and lean, the summary
bounded."""

from __future__ import annotations

import json
import os
import tracemalloc
from pathlib import Path

import pytest
import torch

from mergekit_dpt.analysis.render import MAX_GROUP_ROWS as ANALYSIS_ROWS
from mergekit_dpt.cli.inspect_cmd import MAX_GROUP_ROWS, aligned_lines, describe
from mergekit_dpt.errors import CheckpointError
from mergekit_dpt.io import open_checkpoint, save_file
from mergekit_dpt.io.jsonio import MAX_DEPTH, nesting_exceeds
from tests.adversarial.contract import assert_no_traceback, cli
from tests.adversarial.hostile import (
    Good,
    assert_refused_everywhere,
    deep_header,
    entry,
    good_inputs,
    raw_safetensors,
    zero_tensor_header,
)


@pytest.fixture
def good(tmp_path: Path) -> Good:
    return good_inputs(tmp_path / "good")


@pytest.fixture(scope="module")
def wide(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return zero_tensor_header(tmp_path_factory.mktemp("wide") / "wide.safetensors", 100_000)


def test_200000_nested_brackets_are_one_error_line(tmp_path: Path, good: Good) -> None:
    bad = deep_header(tmp_path / "deep.safetensors", 200_000)
    assert bad.stat().st_size > 400_000
    assert_refused_everywhere(bad, good, tmp_path, bad, "corrupt safetensors header",
                              f"nests more than {MAX_DEPTH} levels")


@pytest.mark.parametrize("depth", [MAX_DEPTH - 3, MAX_DEPTH + 1, 2 * MAX_DEPTH + 1, 5_000])
def test_any_nesting_depth_is_a_checkpoint_error(tmp_path: Path, depth: int) -> None:
    bad = deep_header(tmp_path / "deep.safetensors", depth)
    with pytest.raises(CheckpointError, match=r"deep\.safetensors"):
        open_checkpoint(bad)


def test_brackets_inside_strings_do_not_count(tmp_path: Path) -> None:
    deep_text = "[" * 10_000 + '\\"{' * 100
    path = raw_safetensors(tmp_path / "ok.safetensors",
                           {"__metadata__": {"note": deep_text, "mergekit_dpt": "[" * 5000 + "]" * 5000,
                                             "mergekit_dpt.groups": "[" * 5000 + "]" * 5000},
                            "w": entry("F32", [1], 0, 4)}, b"\0" * 4)
    with open_checkpoint(path) as ckpt:
        assert ckpt.metadata()["note"] == deep_text
    outcome = cli("inspect", path)  # deep JSON inside metadata values: no provenance, auto groups
    assert outcome.exit_code == 0, outcome.stderr
    assert_no_traceback(outcome)


@pytest.mark.parametrize(
    ("text", "deep"),
    [
        (b"[]" * 1000, False),
        (b"[" * 64 + b"]" * 64, False),
        (b"[" * 129 + b"]" * 129, True),
        (b"{" * 200 + b"}" * 200, True),
        (b'["' + b"[" * 500 + b'"]', False),
        (b'["\\\\", ' + b"[" * 10 + b"]" * 10 + b"]", False),
        (b'["\\"[[[", ' + b"[" * 200 + b"]" * 200 + b"]", True),
        (b"[" * 500, True),
        (b"[}" * 500, False),  # unbalanced: json.loads reports it
    ],
)
def test_nesting_check(text: bytes, deep: bool) -> None:
    assert nesting_exceeds(text) is deep


def test_100000_tensors_inspect_summary_is_bounded(wide: Path) -> None:
    outcome = cli("inspect", "--no-tensors", wide)
    assert outcome.exit_code == 0, outcome.stderr
    assert_no_traceback(outcome)
    assert len(outcome.stdout.encode()) < 8_000, len(outcome.stdout)
    assert f"... and {100_000 - MAX_GROUP_ROWS:,} more groups" in outcome.stdout
    assert "100000 tensors" in outcome.stdout


def test_100000_tensors_json_lists_every_group(wide: Path) -> None:
    info = describe(str(wide), tensors=False)
    assert len(info["groups"]) == 100_000 and "groups_more" not in info
    assert info["groups"][:3] == [{"name": f"h.{i}", "tensors": 1, "num_params": 0} for i in range(3)]  # natural order


def test_header_parsing_memory_is_a_small_multiple_of_the_header(tmp_path: Path) -> None:
    path = zero_tensor_header(tmp_path / "w.safetensors", 20_000)
    size = os.path.getsize(path)
    open_checkpoint(tmp_path / "w.safetensors").close()  # imports and caches outside the measurement
    tracemalloc.start()
    try:
        with open_checkpoint(path):
            _, opened = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        describe(str(path), tensors=False, group_limit=MAX_GROUP_ROWS)
        _, described = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert opened < 10 * size, opened / size  # was ~14x before the compact parse
    assert described < 20 * size, described / size


def test_many_tensors_are_listed_as_plain_lines(tmp_path: Path) -> None:
    path = zero_tensor_header(tmp_path / "w.safetensors", 3_000)
    outcome = cli("inspect", path)
    assert outcome.exit_code == 0, outcome.stderr
    lines = outcome.stdout.splitlines()
    start = lines.index("tensors")
    assert lines[start + 1].split() == ["name", "shape", "dtype", "numel", "group"]
    assert len(lines) - start - 2 == 3_000 and lines[-1].split() == ["h.999.w", "0", "float32", "0", "h.999"]


def test_aligned_lines() -> None:
    assert aligned_lines(("a", "n"), [("xyz", "1"), ("q", "200")], right={1}) == ["a      n", "xyz    1", "q    200"]


def test_long_metadata_and_many_ties_are_cut(tmp_path: Path) -> None:
    metadata = {f"k{i}": "v" * 500 for i in range(100)}
    path = raw_safetensors(tmp_path / "m.safetensors", {"__metadata__": metadata, "w": entry("F32", [1], 0, 4)},
                           b"\0" * 4)
    outcome = cli("inspect", path)
    assert outcome.exit_code == 0, outcome.stderr
    assert "... and 80 more metadata entries" in outcome.stdout
    assert len(outcome.stdout) < 20_000
    assert json.loads(cli("inspect", "--json", path).stdout)["metadata"] == metadata


def test_markup_in_names_is_printed_as_text(tmp_path: Path) -> None:
    path = raw_safetensors(tmp_path / "[red].safetensors",
                           {"__metadata__": {"[/x]": "[/bold]"}, "[/x].w": entry("F32", [1], 0, 4)}, b"\0" * 4)
    outcome = cli("inspect", path)
    assert outcome.exit_code == 0, outcome.stderr
    assert_no_traceback(outcome)
    assert "[/x].w" in outcome.stdout and "[red].safetensors" in outcome.stdout


def test_analyze_caps_its_group_table_and_prints_names_as_text(tmp_path: Path) -> None:
    def model(seed: int) -> dict[str, torch.Tensor]:
        gen = torch.Generator().manual_seed(seed)
        return {f"layers.{i}.w": torch.randn(3, generator=gen) for i in range(ANALYSIS_ROWS + 10)}

    paths = [tmp_path / name for name in ("base.safetensors", "[red]a.safetensors", "[bold]b.safetensors")]
    for seed, path in enumerate(paths):
        save_file(model(seed), path)
    outcome = cli("analyze", "--base", *paths, "--k", "10", "-q")
    assert outcome.exit_code == 0, outcome.stderr
    assert_no_traceback(outcome)
    assert "... and 10 more groups" in outcome.stdout and "[bold]b only" in outcome.stdout
