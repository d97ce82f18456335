"""``dptmerge motion dpt --state``: a state file that cannot be resumed is one ``Error:`` line naming it, what
differs and what to do; the state and the base are untouched and no output folder appears."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mergekit_dpt.dpt.state import read_state
from mergekit_dpt.motion.checkpoint import save_model
from mergekit_dpt.motion.data.spec import parse_data_spec
from mergekit_dpt.motion.model import preset
from tests.adversarial.contract import Outcome, assert_user_error, cli, sha256_of
from tests.helpers import one_torch_thread  # noqa: F401  (autouse)
from tests.motion.builders import randomised

HINT = "to start afresh, delete it or pass another state path"


def dpt(base: Path, out: Path, state: Path, *extra: object) -> Outcome:
    return cli("motion", "dpt", "--base", base, "-o", out, "--state", state, "--epochs", "1", "--batch-size", "64",
               "--data", "synthetic:100", "--no-cache", "--json", *extra)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A tiny base and the state its finished 1-epoch DPT run left."""
    folder = tmp_path_factory.mktemp("dpt")
    base, state = folder / "base.safetensors", folder / "state.safetensors"
    save_model(randomised(preset("tiny")), base, data=parse_data_spec("synthetic:100").to_dict())
    outcome = dpt(base, folder / "materials", state)
    assert outcome.exit_code == 0, (outcome.stderr, outcome.exception)
    return base, state


def _refused(outcome: Outcome, state: Path, out: Path, *named: str) -> None:
    assert_user_error(outcome, state, *named)
    assert not out.exists()


def test_rerunning_the_finished_command_resumes_it(run: tuple[Path, Path], tmp_path: Path) -> None:
    base, state = run
    steps = read_state(state)["step"]
    outcome = dpt(base, tmp_path / "again", state)
    assert outcome.exit_code == 0, outcome.stderr
    assert json.loads(outcome.stdout)["steps"] == steps == 2


@pytest.mark.parametrize(("options", "named"), [
    (("--allocation", "30:70"), ("other options", "allocation saved {'plan': '1/2', 'pred': '1/2'}")),
    (("--lr", "0.001"), ("other options", "lr saved")),
    (("--epochs", "2"), ("another schedule", "total_steps saved 2, now 4")),
])
def test_a_state_of_another_run(run: tuple[Path, Path], tmp_path: Path, options: tuple[str, ...],
                                named: tuple[str, ...]) -> None:
    base, state = run
    before = sha256_of([state, base])
    _refused(dpt(base, tmp_path / "out", state, *options), state, tmp_path / "out", *named, HINT)
    assert sha256_of([state, base]) == before


@pytest.mark.parametrize("cut", [0, 8, 200, -16], ids=["zero-bytes", "8-bytes", "header-cut", "tail-cut"])
def test_a_damaged_state(run: tuple[Path, Path], tmp_path: Path, cut: int) -> None:
    base, saved = run
    state = tmp_path / "state.safetensors"
    state.write_bytes(saved.read_bytes()[:cut])
    before = sha256_of([state])
    _refused(dpt(base, tmp_path / "out", state), state, tmp_path / "out", HINT)
    assert sha256_of([state]) == before


def test_a_checkpoint_given_as_the_state(run: tuple[Path, Path], tmp_path: Path) -> None:
    base, _ = run
    before = sha256_of([base])
    _refused(dpt(base, tmp_path / "out", base), base, tmp_path / "out", "is not a DPT training state", HINT)
    assert sha256_of([base]) == before


def test_a_folder_as_the_state(run: tuple[Path, Path], tmp_path: Path) -> None:
    base, _ = run
    folder = tmp_path / "states"
    folder.mkdir()
    assert_user_error(dpt(base, tmp_path / "out", folder), code=2)  # click: --state must be a file
    assert list(folder.iterdir()) == [] and not (tmp_path / "out").exists()
