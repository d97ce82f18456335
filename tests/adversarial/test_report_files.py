"""Reports, figures and DPT run files follow the output rule too: a file of the user's is never replaced."""

from __future__ import annotations

from pathlib import Path

import pytest

from mergekit_dpt.errors import OutputError
from mergekit_dpt.io.owned_files import LEDGER, write_owned
from tests.adversarial.contract import assert_user_error, cli, temp_leftovers


def test_our_report_is_replaced_and_the_users_is_not(tmp_path: Path) -> None:
    target = tmp_path / "results.json"
    write_owned(target, "{}\n")
    write_owned(target, '{"a": 1}\n')  # ours and unchanged: replaced
    assert target.read_text() == '{"a": 1}\n' and (tmp_path / LEDGER).is_file()
    target.write_text("edited by the user\n")  # now the user's
    with pytest.raises(OutputError, match="did not write"):
        write_owned(target, "{}\n")
    mine = tmp_path / "notes.md"
    mine.write_text("mine")
    with pytest.raises(OutputError, match=r"notes\.md"):
        write_owned(mine, "# table\n")
    assert mine.read_text() == "mine" and target.read_text() == "edited by the user\n"
    write_owned(mine, "# table\n", overwrite=True)
    (backup,) = tmp_path.glob("notes.md.replaced-*")
    assert backup.read_text() == "mine" and mine.read_text() == "# table\n"
    assert temp_leftovers(tmp_path) == []


def test_analyze_plot_never_replaces_a_users_image(trio: tuple[Path, Path, Path], tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    base, plan, pred = trio
    image = tmp_path / "overlap.png"
    image.write_bytes(b"my holiday photo")
    assert_user_error(cli("analyze", "--base", base, plan, pred, "--plot", image), image)
    assert image.read_bytes() == b"my holiday photo"
    fresh = tmp_path / "fresh.png"
    for _ in range(2):  # a figure of ours is replaced by the next run
        assert cli("analyze", "--base", base, plan, pred, "--plot", fresh).exit_code == 0
    assert fresh.read_bytes().startswith(b"\x89PNG")


def test_demo_refuses_a_users_file_in_out_before_it_trains(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    out.mkdir()
    (out / "table.md").write_text("my own table")
    line = assert_user_error(cli("demo", "--quick", "--out", out, "--quiet"), out / "table.md")
    assert "did not write" in line and (out / "table.md").read_text() == "my own table"
