"""PyTorch checkpoints: accepted layouts, refused pickles, tied weights."""

from __future__ import annotations

import os
import pickle
import re
from collections import OrderedDict
from pathlib import Path

import pytest
import torch

from mergekit_dpt.errors import CheckpointError, UnsafeCheckpointError
from mergekit_dpt.io import open_checkpoint, save_file
from tests.io.iohelpers import assert_same


class Evil:
    """A pickle payload that would create a marker file if it were ever unpickled unsafely."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.system, (f"touch {self.marker}",))


class TiedLM(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.embed = torch.nn.Embedding(10, 4)
        self.norm = torch.nn.LayerNorm(4)
        self.lm_head = torch.nn.Linear(4, 10, bias=False)
        self.lm_head.weight = self.embed.weight


def state() -> dict[str, torch.Tensor]:
    return {"w": torch.randn(3, 4), "b": torch.arange(4, dtype=torch.int32), "h": torch.randn(2).half()}


def check_reads(path: Path, expected: dict[str, torch.Tensor], fmt: str = "torch") -> None:
    with open_checkpoint(path) as ckpt:
        assert ckpt.format == fmt
        assert ckpt.keys() == sorted(expected)
        assert ckpt.metadata() == {}
        for name, tensor in expected.items():
            assert_same(ckpt.get_tensor(name), tensor)


@pytest.mark.parametrize("suffix", [".pt", ".pth", ".bin", ".ckpt"])
def test_flat_state_dict(tmp_path: Path, suffix: str) -> None:
    sd = state()
    torch.save(sd, tmp_path / f"m{suffix}")
    check_reads(tmp_path / f"m{suffix}", sd)


def test_legacy_non_zip_format(tmp_path: Path) -> None:
    sd = state()
    torch.save(sd, tmp_path / "old.pt", _use_new_zipfile_serialization=False)
    check_reads(tmp_path / "old.pt", sd)


def test_lightning_checkpoint_nested_under_state_dict(tmp_path: Path) -> None:
    sd = state()
    ckpt = {
        "epoch": 3,
        "global_step": 10,
        "state_dict": OrderedDict(sd),
        "optimizer_states": [{"lr": 0.1}],
        "hyper_parameters": {"lr": 0.1, "name": "x"},
    }
    torch.save(ckpt, tmp_path / "last.ckpt")
    check_reads(tmp_path / "last.ckpt", sd)


def test_state_dict_nested_under_model(tmp_path: Path) -> None:
    sd = state()
    torch.save({"model": sd, "epoch": 1, "args": {"lr": 1e-3}}, tmp_path / "m.pt")
    check_reads(tmp_path / "m.pt", sd)


def test_nested_dict_with_non_tensor_values_is_refused(tmp_path: Path) -> None:
    torch.save({"model": {"w": torch.ones(1), "cfg": {"a": 1}}}, tmp_path / "m.pt")
    with pytest.raises(CheckpointError, match=re.escape("not tensors ('model.cfg')")):
        open_checkpoint(tmp_path / "m.pt")


def test_flat_dict_with_non_tensor_entries_is_refused(tmp_path: Path) -> None:
    torch.save({"w": torch.ones(1), "step": 5}, tmp_path / "m.pt")
    with pytest.raises(CheckpointError, match="'step'") as caught:
        open_checkpoint(tmp_path / "m.pt")
    assert "model.state_dict()" in str(caught.value)


def test_non_dict_contents_are_refused(tmp_path: Path) -> None:
    torch.save([torch.ones(2)], tmp_path / "list.pt")
    with pytest.raises(CheckpointError, match="holds a list, not a dict of tensors"):
        open_checkpoint(tmp_path / "list.pt")


def test_pickled_module_is_refused_with_a_resave_hint(tmp_path: Path) -> None:
    path = tmp_path / "module.pt"
    torch.save(torch.nn.Linear(2, 2), path)
    with pytest.raises(UnsafeCheckpointError) as caught:
        open_checkpoint(path)
    message = str(caught.value)
    assert str(path) in message and "torch.nn.modules.linear.Linear" in message
    assert 'torch.save(model.state_dict(), "model.pt")' in message and "safetensors" in message


@pytest.mark.parametrize("how", ["torch.save", "pickle.dump"])
def test_malicious_pickle_never_runs(tmp_path: Path, how: str) -> None:
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    if how == "torch.save":
        torch.save({"w": torch.ones(1), "x": Evil(marker)}, path)
    else:
        path.write_bytes(pickle.dumps(Evil(marker)))
    with pytest.raises(UnsafeCheckpointError, match="refused to load"):
        open_checkpoint(path)
    assert not marker.exists()


def test_tied_weights_are_aliases_counted_once(tmp_path: Path) -> None:
    model = TiedLM()
    torch.save(model.state_dict(), tmp_path / "lm.pt")
    with open_checkpoint(tmp_path / "lm.pt") as ckpt:
        assert ckpt.keys() == ["embed.weight", "lm_head.weight", "norm.bias", "norm.weight"]
        assert ckpt.aliases == {"lm_head.weight": "embed.weight"}
        assert ckpt.num_params() == 10 * 4 + 4 + 4
        head = ckpt.get_tensor("lm_head.weight")
        assert torch.equal(head, model.embed.weight.detach())
        assert head.data_ptr() != ckpt.get_tensor("embed.weight").data_ptr()


def test_different_views_of_one_storage_are_not_aliases(tmp_path: Path) -> None:
    base = torch.arange(12.0)
    sd = {"a": base[:6], "b": base[6:], "c": base.view(3, 4), "d": base.view(4, 3), "e": base.view(3, 4).t()}
    torch.save(sd, tmp_path / "views.pt")
    with open_checkpoint(tmp_path / "views.pt") as ckpt:
        assert ckpt.aliases == {}
        assert ckpt.num_params() == 6 + 6 + 12 + 12 + 12
        for name, tensor in sd.items():
            got = ckpt.get_tensor(name)
            assert torch.equal(got, tensor) and got.is_contiguous()
        views_print = ckpt.fingerprint()
    save_file(sd, tmp_path / "views.safetensors")
    with open_checkpoint(tmp_path / "views.safetensors") as ckpt:
        assert ckpt.fingerprint() == views_print


def test_empty_tensors_are_never_aliases(tmp_path: Path) -> None:
    torch.save({"a": torch.empty(0), "b": torch.empty(0)}, tmp_path / "e.pt")
    with open_checkpoint(tmp_path / "e.pt") as ckpt:
        assert ckpt.aliases == {}


def test_torch_get_tensor_copies_out_of_the_mapping(tmp_path: Path) -> None:
    torch.save({"w": torch.ones(8)}, tmp_path / "m.pt")
    with open_checkpoint(tmp_path / "m.pt") as ckpt:
        first = ckpt.get_tensor("w")
        first.mul_(3)
        assert torch.equal(ckpt.get_tensor("w"), torch.ones(8))
        buffer = torch.zeros(10)
        assert torch.equal(ckpt.get_tensor("w", out=buffer), torch.ones(8))
        assert torch.equal(buffer[8:], torch.zeros(2))


def test_unsupported_dtype_in_torch_file(tmp_path: Path) -> None:
    torch.save({"z": torch.zeros(2, dtype=torch.complex64)}, tmp_path / "c.pt")
    with pytest.raises(CheckpointError, match=re.escape("tensor 'z' has dtype torch.complex64")):
        open_checkpoint(tmp_path / "c.pt")


def test_header_sha_of_torch_files_follows_names_dtypes_shapes(tmp_path: Path) -> None:
    torch.save({"a": torch.ones(2)}, tmp_path / "1.pt")
    torch.save({"a": torch.zeros(2)}, tmp_path / "2.pt")
    torch.save({"a": torch.zeros(3)}, tmp_path / "3.pt")
    shas = []
    for name in ("1.pt", "2.pt", "3.pt"):
        with open_checkpoint(tmp_path / name) as ckpt:
            shas.append(ckpt.header_sha256())
    assert shas[0] == shas[1] != shas[2]
