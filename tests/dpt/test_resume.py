"""save_state / resume: a run interrupted (an exception, or SIGKILL in a subprocess) and resumed ends
bit-identical to an uninterrupted run with the same seed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mergekit_dpt.dpt import DPTResult, StepInfo, read_log
from mergekit_dpt.dpt.state import read_state
from mergekit_dpt.errors import ParameterError
from mergekit_dpt.io import open_checkpoint
from tests.dpt import _dpt_child as child
from tests.dpt.dpthelpers import bits_equal

CHILD = Path(child.__file__)


class Crash(Exception):
    pass


def _assert_same(a: DPTResult, b: DPTResult) -> None:
    for task in a.tasks:
        assert a.materials[task].keys() == b.materials[task].keys()
        for name, value in a.materials[task].items():
            assert bits_equal(value, b.materials[task][name]), (task, name)
        for name, mask in a.masks[task].items():
            assert torch.equal(mask, b.masks[task][name]), (task, name)
    assert a.log == b.log


@pytest.mark.parametrize(("every", "crash_at", "saved"), [(3, 8, 6), (5, 7, 5)], ids=["mid-epoch", "epoch-end"])
def test_interrupted_and_resumed_run_equals_uninterrupted(tmp_path: Path, every: int, crash_at: int,
                                                          saved: int) -> None:
    reference = child.trainer().fit(child.shuffled_loaders(), epochs=child.EPOCHS)
    state = tmp_path / "state.safetensors"

    def crash(info: StepInfo) -> None:
        if info.step == crash_at:  # the steps after the last saved state are lost
            raise Crash

    with pytest.raises(Crash):
        child.trainer().fit(child.shuffled_loaders(), epochs=child.EPOCHS, state_path=state, state_every=every,
                            on_step=crash)
    assert read_state(state)["step"] == saved
    torch.manual_seed(12345)  # the global RNG is wherever the crash left it; resume must restore it
    resumed = child.trainer().fit(child.shuffled_loaders(), epochs=child.EPOCHS, state_path=state,
                                  state_every=every)
    _assert_same(reference, resumed)
    assert read_state(state)["step"] == reference.log[-1]["step"]  # the final state is written too


def test_resume_refuses_another_run(tmp_path: Path) -> None:
    state = tmp_path / "state.safetensors"
    child.trainer().fit(child.shuffled_loaders(), epochs=1, state_path=state)
    with pytest.raises(ParameterError, match="schedule"):
        child.trainer().fit(child.shuffled_loaders(), epochs=2, state_path=state)
    other = child.trainer()
    other.cfg = type(other.cfg).build(["a", "b"], allocation={"a": 0.3, "b": 0.3}, growth_fraction=0.5,
                                      order="alternate", forced_overlap=0.0, outside="own", lr=0.01,
                                      max_grad_norm=None, seed=0, train_mode=True, log_every=1)
    with pytest.raises(ParameterError, match="other options"):
        other.resume(state)


def _run_child(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(CHILD.parents[2]), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(CHILD), *args], env=env, capture_output=True, text=True, timeout=180)
    if check and proc.returncode != 0:
        raise AssertionError(f"child failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


def _load_saved(folder: Path) -> dict[str, dict[str, torch.Tensor]]:
    out = {}
    for path in sorted(folder.glob("*.safetensors")):
        with open_checkpoint(path) as ckpt:
            out[path.name] = {k: ckpt.get_tensor(k) for k in ckpt.keys()}
    return out


def test_sigkilled_subprocess_resumes_bit_identical(tmp_path: Path) -> None:
    state, out = tmp_path / "state.safetensors", tmp_path / "resumed"
    killed = _run_child(str(out), "--state", str(state), "--kill-at", "11", check=False)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert state.exists() and not out.exists()
    assert read_state(state)["step"] == 9
    _run_child(str(out), "--state", str(state))
    reference = child.trainer().fit(child.shuffled_loaders(), epochs=child.EPOCHS)
    reference.save(tmp_path / "reference")
    resumed, expected = _load_saved(out), _load_saved(tmp_path / "reference")
    assert resumed.keys() == expected.keys()
    for file, tensors in expected.items():
        for name, value in tensors.items():
            assert bits_equal(value, resumed[file][name]) if value.is_floating_point() else torch.equal(
                value, resumed[file][name]), (file, name)
    assert read_log(out / "log.jsonl") == reference.log
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]  # no temp file left behind
