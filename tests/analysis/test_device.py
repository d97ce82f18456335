"""``--device`` of analyze on a machine without CUDA: the CPU path unchanged, refusals exit 1."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from mergekit_dpt import devices
from mergekit_dpt.analysis import analyze, overlap
from mergekit_dpt.cli import main
from mergekit_dpt.devices import DeviceError
from mergekit_dpt.merge import merge
from tests.helpers import perturb, random_model, write


@pytest.fixture
def files(tmp_path: Path) -> list[Path]:
    base = random_model(0)
    return [write(tmp_path / "base.safetensors", base), write(tmp_path / "plan.safetensors", perturb(base, 1)),
            write(tmp_path / "pred.safetensors", perturb(base, 2)), write(tmp_path / "third.safetensors",
                                                                              perturb(base, 3))]


def _cli(*args: object) -> tuple[int, str]:
    result = CliRunner().invoke(main, [str(a) for a in args])
    return result.exit_code, result.output


@pytest.mark.parametrize("scope", ["global", "tensor"])
def test_cli_device_cpu_prints_the_same_report_as_no_flag(files: list[Path], scope: str) -> None:
    base, *tasks = files
    code, plain = _cli("analyze", "--base", base, *tasks[:2], "--json", "--scope", scope)
    assert code == 0, plain
    code, on_cpu = _cli("analyze", "--base", base, *tasks[:2], "--json", "--scope", scope, "--device", "cpu")
    assert code == 0, on_cpu
    assert json.loads(plain) == json.loads(on_cpu)


@pytest.mark.parametrize("device", ["cuda", "cuda:0", "gpu"])
def test_cli_unavailable_device_exits_1_naming_the_option(files: list[Path], device: str,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    base, *tasks = files
    code, text = _cli("analyze", "--base", base, *tasks[:2], "--json", "--device", device)
    assert code == 1 and "--device" in text and "Traceback" not in text, text


def test_python_apis_refuse_cuda_without_cuda(files: list[Path], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    base, *tasks = files
    with pytest.raises(DeviceError, match="CUDA is not available"):
        analyze(base, tasks[:2], device="cuda")
    with pytest.raises(DeviceError, match="CUDA is not available"):
        merge("ties", base, tasks[:2], k=20, device="cuda")


@pytest.mark.parametrize(("num_tasks", "method", "scope"), [(2, "fused", "global"), (3, "fused", "group"),
                                                            (2, "three_pass", "global"), (3, "auto", "tensor")])
def test_the_device_branches_give_the_cpu_report(files: list[Path], num_tasks: int, method: str, scope: str,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """Histograms and dot products summed as on a device (one transfer per pass) while staying on the
    CPU: the report is the CPU path's exactly, cosines included."""
    base, *tasks = files
    kwargs = {"base": base, "method": method, "scope": scope, "k": (1, 10, 50)}
    expected = analyze(inputs=tasks[:num_tasks], **kwargs).to_json()
    for module in (devices, overlap):
        monkeypatch.setattr(module, "is_cpu", lambda device: False)
    forced = analyze(inputs=tasks[:num_tasks], **kwargs).to_json()
    assert forced == expected
