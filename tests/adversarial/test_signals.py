"""Signals mid-write (issue 10, case 5): SIGINT/SIGTERM/SIGHUP abort and clean up with exit 128 + N;
temp files a SIGKILL leaves are removed by the next run to the same target, and only those."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from mergekit_dpt.io import save_file
from tests.adversarial.contract import cli, sha256_of, temp_leftovers


@pytest.fixture(scope="module")
def large_pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A base and a fine-tune big enough (2 x 64 MiB) that a merge takes a while to write."""
    folder = tmp_path_factory.mktemp("large")
    gen = torch.Generator().manual_seed(0)
    base = {f"l{i}.w": torch.randn(1024, 1024, generator=gen) for i in range(16)}
    save_file(base, folder / "base.safetensors")
    save_file({k: v + 0.01 for k, v in base.items()}, folder / "ft.safetensors")
    return folder / "base.safetensors", folder / "ft.safetensors"


def start_merge(pair: tuple[Path, Path], out: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "mergekit_dpt.cli", "merge", "-m", "task_arithmetic", "-q",
                             "--base", str(pair[0]), str(pair[1]), "-o", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for_temp(proc: subprocess.Popen[str], folder: Path, timeout: float = 60) -> bool:
    """True once a temp file of ours exists beside the target while the process still runs."""
    end = time.monotonic() + timeout
    while time.monotonic() < end and proc.poll() is None:
        if temp_leftovers(folder):
            return True
        time.sleep(0.005)
    return False


def interrupt_mid_write(pair: tuple[Path, Path], out: Path, signum: int) -> tuple[int, str]:
    for _ in range(3):  # the merge may finish before the signal lands on a fast machine: try again
        proc = start_merge(pair, out)
        if wait_for_temp(proc, out.parent):
            proc.send_signal(signum)
            _, stderr = proc.communicate(timeout=60)
            if not out.exists():
                return proc.returncode, stderr
        proc.communicate(timeout=60)
        out.unlink(missing_ok=True)
    pytest.skip("the merge always finished before the signal arrived")


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_a_signal_mid_write_aborts_cleanly(large_pair: tuple[Path, Path], tmp_path: Path, signum: int) -> None:
    before = sha256_of(large_pair)
    code, stderr = interrupt_mid_write(large_pair, tmp_path / "m.safetensors", signum)
    assert code == 128 + signum, stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("Aborted: ") and "Traceback" not in stderr, stderr
    assert signal.Signals(signum).name in lines[0] or signum == signal.SIGINT
    assert temp_leftovers(tmp_path) == [] and not (tmp_path / "m.safetensors").exists()
    assert sha256_of(large_pair) == before


def test_a_killed_runs_temp_file_is_removed_by_the_next_run(large_pair: tuple[Path, Path], tmp_path: Path) -> None:
    out = tmp_path / "m.safetensors"
    proc = start_merge(large_pair, out)
    if not wait_for_temp(proc, tmp_path):
        proc.communicate(timeout=60)
        pytest.skip("the merge finished before it could be killed")
    proc.kill()
    proc.communicate(timeout=60)
    left = temp_leftovers(tmp_path)
    assert len(left) == 1 and f".{proc.pid}-" in left[0]
    outcome = cli("merge", "-m", "task_arithmetic", "-q", "--base", large_pair[0], large_pair[1], "-o", out)
    assert outcome.exit_code == 0, outcome.stderr
    assert any("removed 1 temporary file(s)" in w and left[0] in w for w in outcome.warnings), outcome.stderr
    assert temp_leftovers(tmp_path) == [] and out.is_file()


def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_only_stale_temps_of_our_pattern_are_removed(trio: tuple[Path, Path, Path], tmp_path: Path) -> None:
    base, plan, _ = trio
    out = tmp_path / "m.safetensors"
    stale = tmp_path / f".m.safetensors.{dead_pid()}-0123456789ab.tmp"
    stale_folder = tmp_path / f".m.safetensors.{dead_pid()}-ba9876543210.tmp"
    stale.write_bytes(b"partial")
    stale_folder.mkdir()
    (stale_folder / "model.safetensors").write_bytes(b"partial")
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        alive = tmp_path / f".m.safetensors.{live.pid}-0123456789ab.tmp"  # another run, still writing
        alive.write_bytes(b"in progress")
        users = [tmp_path / ".m.safetensors.backup.tmp", tmp_path / f".other.{dead_pid()}-0123456789ab.tmp"]
        for path in users:
            path.write_bytes(b"the user's")
        outcome = cli("merge", "-m", "task_arithmetic", "--base", base, plan, "-o", out)
        assert outcome.exit_code == 0, outcome.stderr
        assert "removed 2 temporary file(s)" in outcome.warnings[0]
        assert not stale.exists() and not stale_folder.exists()
        assert alive.read_bytes() == b"in progress" and all(p.read_bytes() == b"the user's" for p in users)
    finally:
        live.kill()
        live.wait()


def test_the_temp_name_carries_the_pid(trio: tuple[Path, Path, Path], tmp_path: Path) -> None:
    from mergekit_dpt.io.atomic import temp_sibling

    name = temp_sibling(tmp_path / "m.safetensors").name
    assert name.startswith(f".m.safetensors.{os.getpid()}-") and name.endswith(".tmp")
