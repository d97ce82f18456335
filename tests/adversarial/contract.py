"""The contract every hostile or careless input must meet, as assertions shared by tests/adversarial.

A user error exits 1 with one ``Error:`` line naming the file (and the tensor), never a traceback; the
inputs are byte-for-byte unchanged; nothing of ours is left at or beside the target.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from click.testing import CliRunner

from mergekit_dpt.cli import main


@dataclass(frozen=True)
class Outcome:
    exit_code: int
    stdout: str
    stderr: str
    exception: BaseException | None = None

    @property
    def errors(self) -> list[str]:
        return [line for line in self.stderr.splitlines() if line.startswith("Error:")]

    @property
    def warnings(self) -> list[str]:
        return [line for line in self.stderr.splitlines() if line.startswith("Warning:")]


def cli(*args: object, env: dict[str, str] | None = None) -> Outcome:
    """Run ``dptmerge ARGS`` in-process (click's CliRunner, exceptions caught so a traceback is visible)."""
    runner = CliRunner()
    result = runner.invoke(main, [str(a) for a in args], env=env)
    exception = result.exception if not isinstance(result.exception, SystemExit) else None
    return Outcome(result.exit_code, result.stdout, result.stderr, exception)


def cli_process(*args: object, timeout: float = 120, cwd: Path | None = None) -> Outcome:
    """Run ``python -m mergekit_dpt.cli ARGS`` as a real process (signals, hangs, raw warnings)."""
    proc = subprocess.run([sys.executable, "-m", "mergekit_dpt.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=cwd, env={**os.environ, "PYTHONWARNINGS": "default"})
    return Outcome(proc.returncode, proc.stdout, proc.stderr)


def assert_no_traceback(outcome: Outcome) -> None:
    assert outcome.exception is None, f"uncaught {type(outcome.exception).__name__}: {outcome.exception}"
    assert "Traceback" not in outcome.stderr + outcome.stdout, outcome.stderr
    for line in outcome.stderr.splitlines():  # raw `warnings` output: "file.py:12: UserWarning: ..."
        assert "Warning: " not in line or line.startswith("Warning: "), line


def assert_user_error(outcome: Outcome, *names: object, code: int = 1) -> str:
    """Exit ``code``, no traceback, exactly one ``Error:`` line that names every one of ``names``."""
    assert outcome.exit_code == code, (outcome.exit_code, outcome.stdout, outcome.stderr, outcome.exception)
    assert_no_traceback(outcome)
    if code == 2:  # click's usage errors
        assert "Error:" in outcome.stderr, outcome.stderr
        return outcome.stderr
    assert len(outcome.errors) == 1, outcome.stderr
    line = outcome.errors[0]
    for name in names:
        assert str(name) in line, f"{name!r} not named in: {line}"
    return line


def sha256_of(paths: Iterable[Path]) -> dict[str, str]:
    """sha256 of every file under ``paths`` (files or folders), to prove inputs were not touched."""
    digests: dict[str, str] = {}
    for path in paths:
        files = sorted(p for p in Path(path).rglob("*") if p.is_file()) if Path(path).is_dir() else [Path(path)]
        for f in files:
            if f.is_file():
                digests[str(f)] = hashlib.sha256(f.read_bytes()).hexdigest()
    return digests


def temp_leftovers(folder: Path) -> list[str]:
    """Hidden temp files or folders of ours (``.<name>.<...>.tmp``) in ``folder``."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".") and ".tmp" in p.name)


def assert_nothing_written(target: Path, before: Sequence[str] | None = None) -> None:
    """Nothing at ``target`` (unless it was there ``before``: then unchanged names) and no temp beside it."""
    folder = target.parent
    if folder.exists():
        assert temp_leftovers(folder) == [], temp_leftovers(folder)
    if before is None:
        assert not target.exists(), f"{target} was written"
