"""``--device`` of merge on a machine without CUDA: parsing, refusals, and the CPU path unchanged."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from mergekit_dpt import devices
from mergekit_dpt.cli import main
from mergekit_dpt.devices import DeviceBuffers, DeviceError, parse_device
from mergekit_dpt.errors import MergekitDPTError
from mergekit_dpt.merge import build_plan, engine, merge, method_names, stats
from mergekit_dpt.merge.engine import TensorMerger, compute_statistics
from tests.merge.mergehelpers import checkpoint_set, perturb, random_model

PARAMS: dict[str, dict] = {"ties": {"k": 20}, "sparse": {"k": 10}, "dare_ties": {"p": 0.5, "k": 30},
                           "localize_stitch": {"k": 5}, "breadcrumbs": {"k": 30}}


@pytest.fixture
def no_cuda(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


def test_parse_device_accepts_cpu_and_none() -> None:
    assert parse_device(None) == parse_device("cpu") == parse_device("cpu:0") == torch.device("cpu")
    assert parse_device(torch.device("cpu")).type == "cpu"


@pytest.mark.parametrize("text", ["tpu", "cuda:x", "", "cpu:1", "meta"])
def test_parse_device_refuses_what_is_not_cpu_or_cuda(text: str) -> None:
    with pytest.raises(DeviceError, match="--device"):
        parse_device(text)


@pytest.mark.usefixtures("no_cuda")
@pytest.mark.parametrize("text", ["cuda", "cuda:0", "cuda:3"])
def test_cuda_without_cuda_is_a_user_error_saying_what_to_do(text: str) -> None:
    with pytest.raises(DeviceError, match=r"CUDA is not available.*--device cpu") as info:
        parse_device(text)
    assert isinstance(info.value, MergekitDPTError)


def test_a_cuda_index_past_the_last_gpu_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert parse_device("cuda") == torch.device("cuda", 0)
    assert parse_device("cuda:1") == torch.device("cuda", 1)
    with pytest.raises(DeviceError, match=r"2 CUDA device\(s\) \(cuda:0..cuda:1\)"):
        parse_device("cuda:2")


def test_cpu_buffers_never_copy() -> None:
    values = torch.arange(5.0)
    assert DeviceBuffers().upload("x", values) is values


@pytest.mark.parametrize("method", ["ties", "sparse", "dare_ties"])
def test_python_device_cpu_is_the_default_bit_for_bit(method: str, tmp_path: Path) -> None:
    base, plan, pred = checkpoint_set(tmp_path)
    default = merge(method, base, [plan, pred], **PARAMS[method]).to_dict()
    on_cpu = merge(method, base, [plan, pred], device="cpu", **PARAMS[method]).to_dict()
    assert default.keys() == on_cpu.keys() and all(torch.equal(default[k], on_cpu[k]) for k in default)


def test_the_cpu_path_allocates_no_device_copies(tmp_path: Path) -> None:
    base, plan, pred = checkpoint_set(tmp_path)
    plan_ = build_plan("ties", base, [plan, pred], params={"k": 20})
    merger = TensorMerger(plan_, compute_statistics(plan_))
    values = [v.clone() for _, v, _ in merger.tensors()]
    assert values and merger._dev._bufs == {} and merger._scratch._bufs == {}


def _cli(*args: object) -> tuple[int, str]:
    result = CliRunner().invoke(main, [str(a) for a in args])
    return result.exit_code, result.output


@pytest.mark.parametrize("method", ["ties", "sparse"])
def test_cli_device_cpu_writes_the_same_bytes_as_no_flag(method: str, tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")  # the provenance date: not a second apart
    base, plan, pred = checkpoint_set(tmp_path)
    extra = ["--k", str(PARAMS[method]["k"])]
    outs = [tmp_path / "default.safetensors", tmp_path / "cpu.safetensors"]
    assert _cli("merge", "--method", method, *extra, "--base", base, plan, pred, "-o", outs[0])[0] == 0
    assert _cli("merge", "--method", method, *extra, "--base", base, plan, pred, "-o", outs[1],
                "--device", "cpu")[0] == 0
    assert outs[0].read_bytes() == outs[1].read_bytes()


@pytest.mark.usefixtures("no_cuda")
@pytest.mark.parametrize("device", ["cuda", "cuda:1", "tpu"])
def test_cli_unavailable_device_exits_1_naming_the_option(device: str, tmp_path: Path) -> None:
    base, plan, pred = checkpoint_set(tmp_path)
    out = tmp_path / "m.safetensors"
    code, text = _cli("merge", "--method", "ties", "--k", "20", "--base", base, plan, pred, "-o", out,
                      "--device", device)
    assert code == 1, text
    assert "--device" in text and "Traceback" not in text
    assert not out.exists()


@pytest.mark.parametrize("method", method_names())
def test_the_device_branches_give_the_cpu_result(method: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The engine's device-side code (separate result buffer copied back, on-device majority sum,
    uploaded statistics) forced on while staying on the CPU: the result is the CPU path's bit for bit."""
    model = random_model(0, num_layers=2, width=40)
    inputs = [perturb(model, 1)] if method == "slerp" else [perturb(model, 1), perturb(model, 2)]
    params = {"seed": 3, **PARAMS.get(method, {})}
    expected = merge(method, model, inputs, **params).to_dict()
    for module in (devices, engine, stats):
        monkeypatch.setattr(module, "is_cpu", lambda device: False)
    forced = merge(method, model, inputs, **params).to_dict()
    assert expected.keys() == forced.keys() and all(torch.equal(expected[k], forced[k]) for k in expected)
