"""mergekit_dpt.checks: one check, one message, for every command."""

from __future__ import annotations

import pytest
import torch

from mergekit_dpt.checks import (
    all_finite,
    check_choice,
    check_finite,
    check_keys,
    check_mask_file,
    check_shape,
    filter_keys,
)
from mergekit_dpt.errors import KeyMismatchError, NonFiniteError, ParameterError, ShapeMismatchError
from mergekit_dpt.taskvector import DictStore


def test_check_keys_lists_both_sides_and_the_remedy() -> None:
    check_keys(["a", "b"], ["b", "a"], "x", "y")
    with pytest.raises(KeyMismatchError) as info:
        check_keys(["a", "b"], ["b", "c"], "x.safetensors", "y.safetensors")
    err = info.value
    assert err.missing == ("a",) and err.unexpected == ("c",)
    assert "missing from y.safetensors: 'a'" in str(err) and "not in x.safetensors: 'c'" in str(err)
    assert "--allow-missing" in str(err)


def test_check_shape_names_tensor_and_both_files() -> None:
    check_shape("w", (2, 3), [2, 3], "a", "b")
    with pytest.raises(ShapeMismatchError, match=r"'w' has shape \[3, 2\] in a but \[2, 3\] in b"):
        check_shape("w", (3, 2), (2, 3), "a", "b")


def test_filters_refuse_bad_regex_and_empty_result() -> None:
    assert filter_keys(["a.w", "a.b", "c.w"], r"\.w$", "^c") == ["a.w"]
    assert filter_keys(["a"], "zzz", None, require=False) == []
    with pytest.raises(ParameterError, match=r"invalid --exclude regex '\('"):
        filter_keys(["a"], None, "(")
    with pytest.raises(ParameterError, match="no tensor is left"):
        filter_keys(["a"], "zzz", None)


def test_check_finite_always_offers_allow_nonfinite() -> None:
    assert all_finite(torch.zeros(0)) and all_finite(torch.full((4,), 3e38))  # the sum overflows, values do not
    check_finite("w", torch.ones(3), "f")
    bad = torch.tensor([1.0, float("nan"), float("inf"), float("-inf")])
    with pytest.raises(NonFiniteError, match=r"'w' of f holds 1 NaN and 2 Inf values.*--allow-nonfinite"):
        check_finite("w", bad, "f")
    with pytest.raises(NonFiniteError, match=r"base.safetensors \(seen in the task vector of f\).*nonfinite"):
        check_finite("w", bad, "f", culprit="base.safetensors")


def test_check_mask_file() -> None:
    shapes = {"w": (2, 2), "b": (2,)}
    store = DictStore({"w": torch.ones(2, 2, dtype=torch.uint8)}, "m")
    check_mask_file(store, "m", ["w", "b"], shapes, {"w", "b"}, complete=True)
    with pytest.raises(KeyMismatchError, match="has no tensor 'b'"):
        check_mask_file(store, "m", ["w", "b"], shapes, {"w", "b"}, complete=False)
    with pytest.raises(KeyMismatchError, match="the base lacks: 'w'"):
        check_mask_file(store, "m", ["b"], {"b": (2,)}, {"b"}, complete=True)
    with pytest.raises(ParameterError, match="bool or uint8"):
        check_mask_file(DictStore({"w": torch.ones(2, 2)}), "m", ["w"], shapes, {"w"}, complete=True)
    with pytest.raises(ShapeMismatchError, match=r"'w' has shape \[4\] in mask file m"):
        check_mask_file(DictStore({"w": torch.ones(4, dtype=torch.bool)}), "m", ["w"], shapes, {"w"}, complete=True)


def test_check_choice() -> None:
    check_choice("a", ("a", "b"), "--scope")
    with pytest.raises(ParameterError, match="unknown --scope 'c'; choose one of a, b"):
        check_choice("c", ("a", "b"), "--scope")


def test_dict_store_implements_the_checkpoint_protocol() -> None:
    tensors = {"w": torch.arange(6.0).reshape(2, 3), "n": torch.tensor(3)}
    with DictStore(tensors, "<mem>", metadata={"a": "b"}) as store:
        assert store.keys() == ["n", "w"] and "w" in store and len(store) == 2 and list(store) == ["n", "w"]
        assert store.info("w").shape == (2, 3) and store.info("w").numel == 6 and store.dtype("n") == torch.int64
        assert torch.equal(store.read_range("w", 2, 5), torch.tensor([2.0, 3.0, 4.0]))
        out = torch.empty(8)
        assert store.get_tensor("w", out=out).shape == (2, 3) and out[5] == 5.0
        assert store.metadata() == {"a": "b"} and store.num_params() == 7
        assert store.files == [] and store.aliases == {} and store.format == "memory"
        assert store.header_sha256() is None and store.fingerprint() is None
        with pytest.raises(KeyMismatchError, match="<mem> has no tensor named 'x'"):
            store.get_tensor("x")
        with pytest.raises(ParameterError, match="outside tensor"):
            store.read_range("w", 4, 7)
    assert tensors["w"][0, 0] == 0.0  # the caller's dict is never touched
