from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from mergekit_dpt.cli import main


def run(*args: str) -> str:
    """The command's stdout (progress and logs go to stderr)."""
    result = CliRunner().invoke(main, list(args), catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result.stdout


@pytest.mark.parametrize(
    ("command", "options"),
    [("pretrain", ["--data", "--config", "--forecaster-term", "--lambda-col", "--epochs", "--device"]),
     ("finetune", ["--task", "--base", "--lambda-col", "--seed"]),
     ("evaluate", ["--data", "--split", "--json"])],
)
def test_help(command: str, options: list[str]) -> None:
    text = run("motion", command, "-h")
    assert text.startswith("Usage:") and all(o in text for o in options)
    assert command in run("motion", "--help")


def test_user_errors_exit_1_with_a_message(tmp_path: Path) -> None:
    runner = CliRunner()
    result = runner.invoke(main, ["motion", "pretrain", "--data", "carla", "-o", str(tmp_path / "m.safetensors")])
    assert result.exit_code == 1 and "Error: unknown data spec" in result.output
    result = runner.invoke(main, ["motion", "pretrain", "--data", f"eth_ucy:{tmp_path}/none", "--fold", "hotel",
                                  "-o", str(tmp_path / "m.safetensors")])
    assert result.exit_code == 1 and "not found" in result.output
    result = runner.invoke(main, ["motion", "evaluate"])
    assert result.exit_code == 1 and "--data is required" in result.output


def test_constant_velocity_only(tmp_path: Path) -> None:
    out = run("motion", "evaluate", "--data", "synthetic:100", "--no-cache", "--json")
    rows = json.loads(out)["rows"]
    assert [r["model"] for r in rows] == ["constant velocity"] and rows[0]["n_samples"] == 10


@pytest.mark.slow
def test_tiny_pretrain_finetune_evaluate(tmp_path: Path) -> None:
    base, plan, pred = (str(tmp_path / f"{n}.safetensors") for n in ("base", "plan", "pred"))
    cache = ["--cache-dir", str(tmp_path / "cache")]
    summary = json.loads(run("motion", "pretrain", "--data", "synthetic:300", "--config", "tiny", "--epochs", "1",
                             "-o", base, "--json", *cache))
    assert summary["stage"] == "pretrain" and summary["n_train"] == 240
    run("motion", "finetune", "--task", "plan", "--base", base, "-o", plan, "--epochs", "1", *cache)
    run("motion", "finetune", "--task", "pred", "--base", base, "-o", pred, "--epochs", "1", "--json", *cache)
    table = run("motion", "evaluate", base, plan, pred, *cache)
    assert "constant velocity" in table and "GT Col" in table
    rows = json.loads(run("motion", "evaluate", base, plan, pred, "--json", *cache))["rows"]
    assert len(rows) == 4 and all(r["n_samples"] == 30 for r in rows)
    result = CliRunner().invoke(main, ["motion", "finetune", "--task", "pred", "--base", base, "-o", base, *cache])
    assert result.exit_code == 1  # never overwrites its input
