"""Masked updates are bit-exact; masks pack, save and load."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mergekit_dpt.dpt import load_mask_file, pack_bits, save_mask_file, unpack_bits
from mergekit_dpt.dpt.masks import MaskedParams, reset_optimizer_state, union
from mergekit_dpt.errors import ParameterError
from mergekit_dpt.io import save_file
from mergekit_dpt.provenance import provenance, read_provenance


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16])
def test_restore_and_gradient_masking_are_bit_exact(dtype: torch.dtype) -> None:
    anchor = torch.tensor([[0.0, -0.0, 1.5, float("nan")], [-2.0, float("inf"), 3.0, -0.0]], dtype=dtype)
    mask = torch.tensor([[True, False, False, True], [False, True, False, False]])
    param = torch.nn.Parameter(anchor.clone())
    param.grad = torch.full_like(anchor, float("nan"))
    masked = MaskedParams({"p": param}, {"p": anchor}, {"p": mask}, {"p": int(mask.sum())})
    ints = {2: torch.int16, 4: torch.int32, 8: torch.int64}[dtype.itemsize]
    masked.mask_gradients()
    assert torch.isnan(param.grad[mask]).all()
    assert (param.grad[~mask].view(ints) == 0).all()  # +0.0 exactly, NaN cleared
    with torch.no_grad():
        param.add_(7.0)
    moved = param.detach().clone()
    masked.restore()
    expected = torch.where(mask, moved, anchor)
    assert torch.equal(param.detach().view(ints), expected.view(ints))


def test_full_and_empty_masks_take_shortcuts() -> None:
    anchor = torch.arange(4.0)
    full, empty = torch.nn.Parameter(anchor + 1), torch.nn.Parameter(anchor + 1)
    masks = {"f": torch.ones(4, dtype=torch.bool), "e": torch.zeros(4, dtype=torch.bool)}
    masked = MaskedParams({"f": full, "e": empty}, {"f": anchor, "e": anchor}, masks, {"f": 4, "e": 0})
    full.grad, empty.grad = torch.ones(4), torch.ones(4)
    masked.mask_gradients()
    masked.restore()
    assert full.grad.tolist() == [1, 1, 1, 1] and empty.grad.tolist() == [0, 0, 0, 0]
    assert torch.equal(full.detach(), anchor + 1) and torch.equal(empty.detach(), anchor)


def test_reset_optimizer_state_zeroes_per_coordinate_state_only() -> None:
    p = torch.nn.Parameter(torch.ones(5))
    opt = torch.optim.Adam([p], lr=0.1, weight_decay=0.1)
    p.grad = torch.ones(5)
    opt.step()
    reset_optimizer_state(opt, p, torch.tensor([1, 3]))
    state = opt.state[p]
    assert state["exp_avg"][[1, 3]].tolist() == [0, 0] and bool((state["exp_avg"][[0, 2, 4]] != 0).all())
    assert float(state["step"]) == 1.0


@settings(max_examples=50, deadline=None)
@given(st.lists(st.booleans(), min_size=0, max_size=40), st.sampled_from([(0,), (1,), (5,), (2, 3)]))
def test_pack_bits_round_trip(flags: list[bool], _shape: tuple[int, ...]) -> None:
    mask = torch.tensor(flags, dtype=torch.bool)
    packed = pack_bits(mask)
    assert packed.dtype == torch.uint8 and packed.numel() == (len(flags) + 7) // 8
    assert torch.equal(unpack_bits(packed, mask.shape), mask)


def test_mask_file_round_trip_and_format(tmp_path: Path) -> None:
    mask = {"w": torch.tensor([[True, False], [False, True]]), "b": torch.tensor([False, True, True])}
    path = tmp_path / "a.mask.safetensors"
    save_mask_file(path, mask, provenance("mask", task="a", complete=True))
    loaded = load_mask_file(path)
    assert set(loaded) == {"w", "b"} and all(torch.equal(loaded[k], mask[k]) for k in mask)
    from mergekit_dpt.io import open_checkpoint

    with open_checkpoint(path) as ckpt:
        record = read_provenance(ckpt.metadata())
    assert record is not None and record["kind"] == "mask" and record["task"] == "a"
    with pytest.raises(ParameterError, match="bool"):
        save_mask_file(tmp_path / "bad.safetensors", {"w": torch.ones(2)}, {})
    save_file({"w": torch.ones(2)}, tmp_path / "float.safetensors")
    with pytest.raises(ParameterError, match=r"'w' in .*float.safetensors has dtype torch.float32; masks are bool"):
        load_mask_file(tmp_path / "float.safetensors")  # the checks of mergekit_dpt.checks.check_mask_file
    save_file({"w": torch.tensor([0, 1, 2], dtype=torch.uint8)}, tmp_path / "u8.safetensors")
    assert load_mask_file(tmp_path / "u8.safetensors")["w"].tolist() == [False, True, True]


def test_union_is_coordinatewise_or() -> None:
    a = {"w": torch.tensor([True, False, False])}
    b = {"w": torch.tensor([False, False, True]), "v": torch.tensor([True])}
    out = union([a, b])
    assert out["w"].tolist() == [True, False, True] and out["v"].tolist() == [True]
    assert a["w"].tolist() == [True, False, False]  # inputs untouched
