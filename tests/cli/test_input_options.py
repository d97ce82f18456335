"""``merge``, ``analyze`` and ``extract`` take their input flags from one decorator and one options object."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from mergekit_dpt.cli import main
from mergekit_dpt.errors import ParameterError
from mergekit_dpt.taskvector.options import InputOptions
from tests.helpers import perturb, random_model, write

SHARED = ("--base", "--include", "--exclude", "--allow-missing", "--allow-nonfinite")
MULTI = ("--names", "--task-vectors")


def _flags(command: str) -> set[str]:
    from mergekit_dpt.cli import main as group

    cmd = group.get_command(None, command)  # type: ignore[arg-type]
    assert cmd is not None
    return {opt for p in cmd.params for opt in p.opts}


def test_the_three_commands_accept_the_same_input_flags() -> None:
    flags = {c: _flags(c) for c in ("merge", "analyze", "extract")}
    for command, have in flags.items():
        assert set(SHARED) <= have, command
    assert set(MULTI) <= flags["merge"] and set(MULTI) <= flags["analyze"]
    assert "--dtype" in flags["merge"] and "--dtype" in flags["extract"]


@pytest.mark.parametrize("command", ["merge", "analyze", "extract"])
def test_a_bad_regex_is_refused_alike_before_any_file_opens(command: str, tmp_path: Path) -> None:
    base = write(tmp_path / "base.safetensors", random_model(0))
    ft = write(tmp_path / "ft.safetensors", perturb(random_model(0), 1))
    args = {"merge": ["-m", "task_arithmetic", str(ft), "-o", str(tmp_path / "m.safetensors")],
            "analyze": [str(ft), str(ft)], "extract": [str(ft), "-o", str(tmp_path / "t.safetensors")]}[command]
    result = CliRunner().invoke(main, [command, *args, "--base", str(base), "--include", "("])
    assert result.exit_code == 1 and "invalid --include regex '('" in result.output
    assert not (tmp_path / "m.safetensors").exists() and not (tmp_path / "t.safetensors").exists()


def test_input_options_object() -> None:
    opts = InputOptions(base="b", include="^a", allow_missing=True)
    assert opts.reading() == {"base": "b", "names": None, "task_vectors": False, "allow_missing": True,
                              "include": "^a", "exclude": None}
    assert opts.replace(names=["x"]).names == ["x"] and opts.names is None
    with pytest.raises(ParameterError, match="invalid --exclude regex"):
        InputOptions(exclude="[")
