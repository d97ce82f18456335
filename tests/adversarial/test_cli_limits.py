"""Limits and repeated inputs in analyze: a clear error or warning, never a traceback."""

from __future__ import annotations

from pathlib import Path

from tests.adversarial.contract import assert_user_error, cli


def test_more_tasks_than_analyze_can_count_is_a_clear_error(trio: tuple[Path, Path, Path], tmp_path: Path) -> None:
    base, plan, _ = trio
    links = []
    for i in range(21):
        link = tmp_path / f"p{i}.safetensors"
        link.symlink_to(plan)
        links.append(link)
    assert_user_error(cli("analyze", "--base", base, *links), "at most 20", "got 21")


def test_the_same_input_twice_in_analyze_is_a_warning(trio: tuple[Path, Path, Path]) -> None:
    base, plan, pred = trio
    outcome = cli("analyze", "--base", base, plan, pred, plan.parent / "." / plan.name, "--k", "10")
    assert outcome.exit_code == 0, outcome.stderr
    assert any("given twice" in w for w in outcome.warnings), outcome.stderr
