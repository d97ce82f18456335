"""examples/dpt_any_module.py at small size: train -> analyze -> merge."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "dpt_any_module.py"


def _load() -> ModuleType:
    spec = importlib.util.spec_from_file_location("dpt_any_module", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_example_small(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    example = _load()
    report = example.run(example.SMALL, tmp_path)
    assert set(report["overlap"]["dpt"].values()) == {0.0}  # disjoint by construction, at every K
    assert all(v > 1.0 for k, v in report["overlap"]["plain"].items() if k >= 10)
    kept = report["gain_kept"]
    assert min(kept["dpt_material"].values()) > 0.7
    for task in ("a", "b"):
        assert kept["dpt_merged_k25"][task] > 0.6
        assert kept["dpt_merged_k25"][task] > kept["plain_merged_k25"][task]
    assert (tmp_path / "dpt" / "a.mask.safetensors").exists()
    assert "Overlap(K)" in example.render(report)
    assert example.main(["--small", "--out", str(tmp_path / "cli")]) == 0
    assert "dpt_merged_k25" in capsys.readouterr().out
