"""``dptmerge analyze a.safetensors b.safetensors`` on task vectors saved by any tool (no metadata of
ours): taken as task vectors, unless the two files look like fine-tunes of one model (then --base is
asked for), and ``--task-vectors`` forces the first reading."""

from __future__ import annotations

import json
from pathlib import Path

import safetensors.torch
import torch
from click.testing import CliRunner

from mergekit_dpt.cli import main
from mergekit_dpt.taskvector.loading import FINETUNE_RATIO, _distance_ratio
from mergekit_dpt.taskvector.stores import DictStore


def _plain(path: Path, tensors: dict[str, torch.Tensor]) -> Path:
    safetensors.torch.save_file(tensors, str(path))  # no metadata at all
    return path


def _vectors(seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"a.weight": torch.randn(40, 30, generator=g), "b.weight": torch.randn(200, generator=g)}


def _run(*args: object) -> object:
    return CliRunner().invoke(main, [str(a) for a in args])


def test_plain_task_vectors_are_analysed_without_a_base(tmp_path: Path) -> None:
    a, b = _plain(tmp_path / "a.safetensors", _vectors(1)), _plain(tmp_path / "b.safetensors", _vectors(2))
    auto = _run("analyze", a, b, "--k", "10,50", "--json")
    assert auto.exit_code == 0, auto.output
    forced = _run("analyze", a, b, "--k", "10,50", "--json", "--task-vectors")
    assert forced.exit_code == 0, forced.output
    assert json.loads(auto.output) == json.loads(forced.output)
    # the overlap is the one of the raw tensors: at K = 100% every coordinate is active in both
    full = json.loads(_run("analyze", a, b, "--k", "100", "--json").output)
    assert full["results"][0]["overlap_percent"] == 100.0 and full["results"][0]["conflict"] == 1400


def test_two_finetunes_of_one_model_ask_for_the_base(tmp_path: Path) -> None:
    base = _vectors(0)
    g = torch.Generator().manual_seed(5)
    ft = [{k: v + 0.01 * torch.randn(v.shape, generator=g) for k, v in base.items()} for _ in range(2)]
    a, b = _plain(tmp_path / "ft1.safetensors", ft[0]), _plain(tmp_path / "ft2.safetensors", ft[1])
    refused = _run("analyze", a, b)
    assert refused.exit_code == 1
    assert "look like fine-tuned weights" in refused.output and "--base" in refused.output
    assert "ft1.safetensors" in refused.output
    assert _run("analyze", a, b, "--task-vectors").exit_code == 0  # the user's word wins
    with_base = _run("analyze", "--base", _plain(tmp_path / "base.safetensors", base), a, b)
    assert with_base.exit_code == 0, with_base.output


def test_the_distance_ratio_is_the_sampled_relative_distance() -> None:
    x = {"w": torch.tensor([3.0, 4.0])}
    y = {"w": torch.tensor([3.0, 3.0])}
    assert abs(_distance_ratio(DictStore(x), DictStore(y)) - 1 / 5) < 1e-12  # type: ignore[operator]
    independent = _distance_ratio(DictStore(_vectors(1)), DictStore(_vectors(2)))
    assert independent is not None and independent > FINETUNE_RATIO  # about sqrt(2) for independent vectors
