"""-q silences everything but errors and warnings: no progress bar and no summary line."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from mergekit_dpt.cli import main
from tests.helpers import perturb, random_model, write


def test_quiet_merge_prints_nothing_but_still_writes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")  # the provenance date: not a second apart
    base = write(tmp_path / "base.safetensors", random_model(0))
    ft = write(tmp_path / "ft.safetensors", perturb(random_model(0), 1))
    args = ["merge", "-m", "task_arithmetic", "--base", str(base), str(ft)]
    loud = CliRunner().invoke(main, [*args, "-o", str(tmp_path / "a.safetensors")])
    assert loud.exit_code == 0 and "merged" in loud.output
    quiet = CliRunner().invoke(main, [*args, "-o", str(tmp_path / "b.safetensors"), "-q"])
    assert quiet.exit_code == 0 and quiet.output == ""
    assert (tmp_path / "b.safetensors").read_bytes() == (tmp_path / "a.safetensors").read_bytes()
    failed = CliRunner().invoke(main, [*args, "-o", str(tmp_path / "b.pt"), "-q"])
    assert failed.exit_code == 1 and "Error:" in failed.output  # errors still print
