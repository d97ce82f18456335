"""FIFOs, devices, sockets and folders under a checkpoint's name are refused at once, never read.

Opening a FIFO for reading blocks until a writer appears, so a regression would hang: the FIFO
cases run the real CLI in a subprocess with a timeout, and the API cases in a worker thread that the
test abandons (and fails) if it does not return in time.
"""

from __future__ import annotations

import json
import os
import socket
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from mergekit_dpt.errors import CheckpointError
from mergekit_dpt.io import open_checkpoint
from tests.adversarial.contract import assert_user_error, cli_process
from tests.adversarial.hostile import Good, assert_refused_everywhere, good_inputs, valid_file

pytestmark = pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="POSIX special files")
SECONDS = 60  # a process that has not answered by then is hanging


@pytest.fixture
def good(tmp_path: Path) -> Good:
    return good_inputs(tmp_path / "good")


@pytest.fixture
def fifo(tmp_path: Path) -> Iterator[Path]:
    path = tmp_path / "x.safetensors"
    os.mkfifo(path)
    yield path
    _unblock(path)


def _unblock(path: Path) -> None:
    """Open the FIFO's write end without blocking, so a reader stuck in open() (a regression) is released."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK)
    except OSError:
        return  # no reader is waiting
    os.close(fd)


def _within(seconds: float, call: Callable[[], object]) -> BaseException | None:
    """The exception ``call`` raised, run in a daemon thread; fails the test if it takes longer."""
    outcome: list[BaseException | None] = []

    def run() -> None:
        try:
            call()
            outcome.append(None)
        except BaseException as exc:  # handed to the test
            outcome.append(exc)

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(seconds)
    assert outcome, f"still blocked after {seconds} s"
    return outcome[0]


def _refused(path: Path, *words: str) -> None:
    error = _within(SECONDS, lambda: open_checkpoint(path).close())
    assert isinstance(error, CheckpointError), repr(error)
    for word in (str(path), *words):
        assert word in str(error)


@pytest.mark.parametrize("command", ["inspect", "merge"])
def test_fifo_is_refused_without_blocking_in_a_real_process(fifo: Path, good: Good, tmp_path: Path,
                                                            command: str) -> None:
    args = ["inspect", fifo] if command == "inspect" else [
        "merge", "--method", "task_arithmetic", "--base", good.base, fifo, "-o", tmp_path / "out.safetensors", "-q"]
    outcome = cli_process(*args, timeout=SECONDS)
    assert_user_error(outcome, fifo, "named pipe (FIFO)")
    assert not (tmp_path / "out.safetensors").exists()


def test_fifo_through_every_command_in_process(fifo: Path, good: Good, tmp_path: Path) -> None:
    error = _within(SECONDS, lambda: assert_refused_everywhere(fifo, good, tmp_path, fifo, "named pipe (FIFO)"))
    assert error is None, error


@pytest.mark.parametrize("suffix", [".safetensors", ".pt", ".bin", ".safetensors.index.json"])
def test_fifo_is_refused_for_every_file_kind(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"x{suffix}"
    os.mkfifo(path)
    try:
        _refused(path, "named pipe (FIFO)")
    finally:
        _unblock(path)


def test_fifo_shard_named_by_an_index(tmp_path: Path, good: Good) -> None:
    folder = tmp_path / "hf"
    folder.mkdir()
    valid_file(folder / "model-00001-of-00002.safetensors")
    os.mkfifo(folder / "model-00002-of-00002.safetensors")
    weight_map = {"layers.0.w": "model-00001-of-00002.safetensors", "x": "model-00002-of-00002.safetensors"}
    (folder / "model.safetensors.index.json").write_text(json.dumps({"weight_map": weight_map}))
    try:
        _refused(folder, "model-00002-of-00002.safetensors", "named pipe (FIFO)")
    finally:
        _unblock(folder / "model-00002-of-00002.safetensors")


def test_fifo_as_the_hf_index(tmp_path: Path) -> None:
    os.mkfifo(tmp_path / "model.safetensors.index.json")
    try:
        _refused(tmp_path, "model.safetensors.index.json", "named pipe (FIFO)")
    finally:
        _unblock(tmp_path / "model.safetensors.index.json")


@pytest.mark.skipif(not Path("/dev/zero").exists(), reason="needs /dev/zero")
@pytest.mark.parametrize("name", ["x.safetensors", "x.pt", "x.bin", "model.safetensors.index.json"])
def test_dev_zero_behind_a_symlink(tmp_path: Path, good: Good, name: str) -> None:
    link = tmp_path / name
    link.symlink_to("/dev/zero")
    _refused(link, "is a device")
    if name.endswith((".safetensors", ".pt")):
        assert_refused_everywhere(link, good, tmp_path, link, "is a device")


def test_dev_zero_given_directly() -> None:
    if not Path("/dev/zero").exists():
        pytest.skip("needs /dev/zero")
    # no checkpoint suffix: refused by name before anything is opened
    _refused(Path("/dev/zero"), "unrecognised checkpoint file name")


def test_socket_named_like_a_checkpoint(tmp_path: Path) -> None:
    path = tmp_path / "s.safetensors"
    if len(str(path)) > 100:  # AF_UNIX paths are limited to ~108 bytes
        pytest.skip("temporary path too long for a unix socket")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        server.bind(str(path))
        _refused(path, "is a socket")
    finally:
        server.close()


def test_folder_named_as_a_shard(tmp_path: Path) -> None:
    folder = tmp_path / "hf"
    (folder / "model-00001-of-00001.safetensors").mkdir(parents=True)
    index = {"weight_map": {"w": "model-00001-of-00001.safetensors"}}
    (folder / "model.safetensors.index.json").write_text(json.dumps(index))
    _refused(folder, "model-00001-of-00001.safetensors", "is a folder")
