"""The README's merging section (kept in README_merging.md beside this file) runs as written."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mergekit_dpt.io import save_file
from mergekit_dpt.taskvector import TaskVector

SECTION = Path(__file__).with_name("README_merging.md")
_BLOCK = re.compile(r"^```(\w+)\n(.*?)^```", re.MULTILINE | re.DOTALL)


def _quick_start_files(folder: Path) -> None:
    """What the README's quick start creates before this section: base, plan, pred, tau_*."""
    gen = torch.Generator().manual_seed(0)
    base = {f"layers.{i}.{p}.weight": torch.randn(64, 64, generator=gen) for i in range(4) for p in ("attn", "mlp")}
    base["embed.weight"] = torch.randn(100, 64, generator=gen)
    save_file(base, folder / "base.safetensors")
    for task, seed in (("plan", 1), ("pred", 2)):
        g = torch.Generator().manual_seed(seed)
        save_file({k: v + 0.01 * torch.randn(v.shape, generator=g) for k, v in base.items()},
                  folder / f"{task}.safetensors")
        TaskVector.from_checkpoints(folder / "base.safetensors", folder / f"{task}.safetensors").save(
            folder / f"tau_{task}.safetensors", _task_vector_metadata(folder))


def _task_vector_metadata(folder: Path) -> dict[str, str]:
    import json

    from mergekit_dpt.io import open_checkpoint
    from mergekit_dpt.taskvector.loading import TASK_VECTOR_KIND, base_identity

    with open_checkpoint(folder / "base.safetensors") as reader:
        return {"mergekit_dpt": json.dumps({"kind": TASK_VECTOR_KIND, "base": base_identity(reader)})}


@pytest.mark.slow
def test_the_merging_section_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    _quick_start_files(tmp_path)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    namespace: dict[str, object] = {"__name__": "__readme__"}
    blocks = [(lang, body) for lang, body in _BLOCK.findall(SECTION.read_text()) if lang in ("bash", "python")]
    assert len(blocks) >= 4
    for index, (lang, body) in enumerate(blocks):
        if lang == "python":
            exec(compile(body, f"merging block {index}", "exec"), namespace)
            continue
        result = subprocess.run(["bash", "-euo", "pipefail", "-c", body], cwd=tmp_path, env=env,
                                capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, f"block {index} failed:\n{body}\n{result.stdout}\n{result.stderr}"
    for name in ("sparse.safetensors", "ties.safetensors", "ties_tensor", "dare.safetensors", "sparse_dpt.safetensors",
                 "ties_mergekit.safetensors", "sparse_recipe.safetensors", "sparse_api.safetensors", "max.safetensors"):
        assert (tmp_path / name).exists(), name
