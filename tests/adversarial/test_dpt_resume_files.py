"""DPTTrainer resume files: a damaged, foreign or mismatched state is an error naming the file, what differs
and how to start afresh (delete it or pass another state path); never a fresh start over it, never an
inner exception. Only a missing file starts afresh. ``dptmerge motion dpt --state``: test_dpt_resume_cli.py.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file
from torch import nn

from mergekit_dpt.dpt import DPTTrainer
from mergekit_dpt.dpt.state import TREE_KEY, read_state
from mergekit_dpt.errors import CheckpointError, MergekitDPTError, ParameterError
from tests.adversarial.contract import sha256_of
from tests.adversarial.motion_files import make_fifo, no_hang
from tests.dpt.dpthelpers import TASKS2, TASKS3, TinyNet, make_batches
from tests.helpers import one_torch_thread  # noqa: F401  (autouse)

HINT = "to start afresh, delete it or pass another state path"


def trainer(model: nn.Module | None = None, tasks: dict[str, Any] | None = None, **options: Any) -> DPTTrainer:
    opts: dict[str, Any] = {"scope": r"^trunk\.", "allocation": {"a": 0.4, "b": 0.4}, "growth_fraction": 0.5,
                            "lr": 0.01, "progress": False, **options}
    return DPTTrainer(model or TinyNet(), tasks or TASKS2, **opts)


def fit(t: DPTTrainer, state: Path, epochs: int = 1) -> Any:
    return t.fit(make_batches(), epochs=epochs, state_path=state, state_every=2)


@pytest.fixture(scope="module")
def saved(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished 1-epoch state of the reference trainer (4 steps)."""
    path = tmp_path_factory.mktemp("state") / "state.safetensors"
    fit(trainer(), path)
    return path


def _refuses(make: Callable[[], DPTTrainer], state: Path, *named: str, epochs: int = 1) -> str:
    """fit() raises a toolkit error naming ``state`` and ``named`` and leaves the file untouched."""
    before = sha256_of([state]) if state.exists() else None
    with pytest.raises(MergekitDPTError) as info:
        fit(make(), state, epochs)
    message = str(info.value)
    for name in (str(state), *named):
        assert name in message, f"{name!r} not in: {message}"
    assert (sha256_of([state]) if state.exists() else None) == before
    return message


def _copy(saved: Path, folder: Path, name: str = "state.safetensors") -> Path:
    path = folder / name
    path.write_bytes(saved.read_bytes())
    return path


def _tree_and_tensors(path: Path) -> tuple[Any, dict[str, torch.Tensor], dict[str, str]]:
    with safe_open(path, "pt") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}
        meta = dict(f.metadata())
    return json.loads(bytes(tensors[TREE_KEY].numpy().tobytes())), tensors, meta


def _with_tree(saved: Path, path: Path, tree: bytes | Any, drop: tuple[str, ...] = ()) -> Path:
    """``saved`` with its tree replaced (raw bytes or a JSON value) and some tensors dropped."""
    _, tensors, meta = _tree_and_tensors(saved)
    raw = tree if isinstance(tree, bytes) else json.dumps(tree).encode()
    tensors = {k: v for k, v in tensors.items() if k not in drop}
    tensors[TREE_KEY] = torch.frombuffer(bytearray(raw), dtype=torch.uint8)
    save_file(tensors, path, meta)
    return path


def _without_field(tree: Any, key: str) -> Any:
    return {"__dict__": [pair for pair in tree["__dict__"] if pair[0] != key]}


# damaged or foreign files -------------------------------------------------------------------------------------
DAMAGED: dict[str, Callable[[Path, Path], Path]] = {
    "zero bytes": lambda s, p: _write(p, b""),
    "random bytes": lambda s, p: _write(p, os.urandom(4096)),
    "truncated in half": lambda s, p: _write(p, s.read_bytes()[: len(s.read_bytes()) // 2]),
    "last bytes cut": lambda s, p: _write(p, s.read_bytes()[:-9]),
    "header cut": lambda s, p: _write(p, s.read_bytes()[:40]),
    "tree not JSON": lambda s, p: _with_tree(s, p, b"{broken"),
    "tree not UTF-8": lambda s, p: _with_tree(s, p, b"\xff\xfe{}"),
    "tree a list": lambda s, p: _with_tree(s, p, [1, 2]),
    "tree of unknown nodes": lambda s, p: _with_tree(s, p, {"version": 1}),
    "a tensor gone": lambda s, p: _with_tree(s, p, _tree_and_tensors(s)[0], drop=("t0",)),
    "no log": lambda s, p: _with_tree(s, p, _without_field(_tree_and_tensors(s)[0], "log")),
    "no fingerprint": lambda s, p: _with_tree(s, p, _without_field(_tree_and_tensors(s)[0], "fingerprint")),
}


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("case", DAMAGED, ids=list(DAMAGED))
def test_a_damaged_state_is_refused_not_restarted(saved: Path, tmp_path: Path, case: str) -> None:
    state = DAMAGED[case](saved, tmp_path / "state.safetensors")
    _refuses(trainer, state, HINT)
    with pytest.raises(CheckpointError, match=re.escape(str(state))):  # resume() directly: the same error
        trainer().resume(state)


def test_a_foreign_safetensors_file_is_no_state(tmp_path: Path) -> None:
    foreign = tmp_path / "my_model.safetensors"
    save_file({"w": torch.ones(3)}, foreign, {"format": "pt"})
    _refuses(trainer, foreign, "is not a DPT training state", HINT)


def test_a_state_of_another_version(saved: Path, tmp_path: Path) -> None:
    tree = _tree_and_tensors(saved)[0]
    tree["__dict__"] = [[k, 99 if k == "version" else v] for k, v in tree["__dict__"]]
    state = _with_tree(saved, tmp_path / "state.safetensors", tree)
    _refuses(trainer, state, "version 99", HINT)


def test_a_named_pipe_as_state_path_does_not_hang(tmp_path: Path) -> None:
    pipe = make_fifo(tmp_path / "state.safetensors")
    with no_hang():
        _refuses(trainer, pipe, "named pipe", HINT)


def test_a_folder_as_state_path(tmp_path: Path) -> None:
    folder = tmp_path / "states"
    folder.mkdir()
    with pytest.raises(ParameterError, match="is a folder; name the state file"):
        fit(trainer(), folder)
    assert list(folder.iterdir()) == []
    with pytest.raises(CheckpointError, match="is a folder, not a DPT state file"):
        trainer().resume(folder)


# a state of another run ---------------------------------------------------------------------------------------
class WiderHead(TinyNet):
    """TinyNet's trunk (the scope) with one more out-of-scope parameter."""

    def __init__(self) -> None:
        super().__init__()
        self.head_d = nn.Linear(12, 2)


OTHER_RUN: dict[str, tuple[Callable[[], DPTTrainer], tuple[str, ...]]] = {
    "a wider model": (lambda: trainer(TinyNet(width=8)), ("another scope", "trunk.0.weight saved [12, 6], now [8, 6]")),
    "other starting weights": (lambda: trainer(TinyNet(seed=3)), ("other starting weights (Theta_0)",)),
    "another parameter outside the scope": (
        lambda: trainer(WiderHead()),
        ("written for another model", "only in this model: 'head_d.weight', 'head_d.bias'"),
    ),
    "a third task": (lambda: trainer(tasks=TASKS3, allocation={"a": 0.3, "b": 0.3, "c": 0.3}),
                     ("other options", "tasks saved ['a', 'b'], now ['a', 'b', 'c']")),
    "renamed tasks": (lambda: trainer(tasks={"x": TASKS2["a"], "y": TASKS2["b"]}, allocation={"x": 0.4, "y": 0.4}),
                      ("other options", "tasks saved ['a', 'b'], now ['x', 'y']")),
    "another allocation": (lambda: trainer(allocation={"a": 0.3, "b": 0.5}), ("allocation saved", "'3/10'")),
    "another scope": (lambda: trainer(scope=r"^trunk\.0\."), ("another scope", "only in the state: 'trunk.3.bias'")),
    "another growth fraction": (lambda: trainer(growth_fraction=0.25), ("growth_fraction saved '1/2', now '1/4'",)),
    "another learning rate": (lambda: trainer(lr=0.02), ("lr saved",)),
    "another optimiser": (lambda: trainer(optimizer=lambda params, task: torch.optim.SGD(params, lr=0.01)),
                          ("other optimisers", "a saved 'Adam', now 'SGD'")),
}


@pytest.mark.parametrize("case", OTHER_RUN, ids=list(OTHER_RUN))
def test_a_state_of_another_run_says_what_differs(saved: Path, tmp_path: Path, case: str) -> None:
    make, named = OTHER_RUN[case]
    _refuses(make, _copy(saved, tmp_path), *named, "resume it with the same model", HINT)


def test_another_number_of_epochs(saved: Path, tmp_path: Path) -> None:
    _refuses(trainer, _copy(saved, tmp_path), "another schedule", "total_steps saved 4, now 8", HINT, epochs=2)


# what must keep working ---------------------------------------------------------------------------------------
def test_only_a_missing_file_starts_afresh(tmp_path: Path) -> None:
    state = tmp_path / "new" / "state.safetensors"
    result = fit(trainer(), state)
    assert read_state(state)["step"] == 4 == result.record["steps_done"]
    again = fit(trainer(), state)  # the same run: resumes at its end, trains no further step
    assert again.record["steps_done"] == 4 and again.log == result.log


def test_resume_of_a_missing_file_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match=r"missing\.safetensors"):
        trainer().resume(tmp_path / "missing.safetensors")


def test_state_every_without_a_state_path(tmp_path: Path) -> None:
    with pytest.raises(ParameterError, match="state_every=2 needs a state_path"):
        trainer().fit(make_batches(), epochs=1, state_every=2)
