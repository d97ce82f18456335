"""Every README example runs: ```bash and ```python blocks, in order, in one temporary folder.

```shell blocks (the set-up commands) and ```text/```console blocks (output) are not executed.
Python blocks share one namespace, as a reader following the README would.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
_BLOCK = re.compile(r"^```(\w+)\n(.*?)^```", re.MULTILINE | re.DOTALL)


def blocks() -> list[tuple[str, str]]:
    return [(lang, body) for lang, body in _BLOCK.findall(README.read_text()) if lang in ("bash", "python")]


def test_readme_has_the_two_setup_commands() -> None:
    first = _BLOCK.search(README.read_text())
    assert first is not None and first.group(1) == "shell"
    lines = [line for line in first.group(2).splitlines() if line.strip()]
    assert lines == ['python -m pip install "torch==2.13.0" -e ".[dev]"', "python -m pytest"]
    ci = (README.parent / ".ci" / "run").read_text()
    assert lines[0] in ci and lines[1] in ci


def test_readme_examples_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    namespace: dict[str, object] = {"__name__": "__readme__"}
    found = blocks()
    assert found, "no runnable README blocks"
    for index, (lang, body) in enumerate(found):
        if lang == "python":
            exec(compile(body, f"README block {index}", "exec"), namespace)
            continue
        result = subprocess.run(["bash", "-euo", "pipefail", "-c", body], cwd=tmp_path, env=env,
                                capture_output=True, text=True, timeout=900)
        assert result.returncode == 0, f"README block {index} failed:\n{body}\n{result.stdout}\n{result.stderr}"
