"""Adapters merged as task vectors (Python API): PEFT's own combination, and bit-equality with dense deltas."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import pytest
import torch

from mergekit_dpt.adapters import open_adapter
from mergekit_dpt.io import open_checkpoint
from mergekit_dpt.merge import merge
from mergekit_dpt.taskvector import TaskVector
from tests.adapters.loras import load_base, make_adapter, save_base

pytest.importorskip("peft")


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("models")
    base = save_base(root / "base")
    a1 = make_adapter(base, root / "a1", seed=1, r=4, lora_alpha=8, target_modules=["q_proj", "v_proj"])
    a2 = make_adapter(base, root / "a2", seed=2, r=4, lora_alpha=4, use_rslora=True,
                      target_modules=["q_proj", "up_proj"])
    return {"base": base, "a1": a1, "a2": a2}


def _merged_delta(method: str, models: dict[str, Path], dense: bool, **params: Any) -> dict[str, torch.Tensor]:
    with open_checkpoint(models["base"]) as base:
        stores = [open_adapter(models[a], base) for a in ("a1", "a2")]
        vectors = [TaskVector.from_store(s) for s in stores]
        if dense:
            vectors = [TaskVector.from_dict({k: s.get_tensor(k) for k in s.keys()}) for s in stores]
        with merge(method, models["base"], vectors, names=["a1", "a2"], **params) as result:
            merged = result.to_dict()
        out = {k: merged[k].float() - base.get_tensor(k).float() for k in merged}
        for s in stores:
            s.close()
    return out


def test_task_arithmetic_equals_peft_cat_combination(models: dict[str, Path]) -> None:
    from peft import PeftModel

    ours = _merged_delta("task_arithmetic", models, dense=False, weights=[0.7, 0.4])
    model = load_base(models["base"])
    before = {k: v.detach().clone() for k, v in model.state_dict().items()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        peft_model = PeftModel.from_pretrained(model, models["a1"], adapter_name="a1")
        peft_model.load_adapter(models["a2"], adapter_name="a2")
        peft_model.add_weighted_adapter(["a1", "a2"], [0.7, 0.4], "sum", combination_type="cat")
        peft_model.set_adapter("sum")
        merged = peft_model.merge_and_unload(adapter_names=["sum"]).state_dict()
    for key, delta in ours.items():
        assert torch.allclose(delta, merged[key] - before[key], rtol=0, atol=1e-5), key
    assert any(delta.abs().max() > 0 for delta in ours.values())


@pytest.mark.parametrize(("method", "params"), [
    ("ties", {"k": 20}), ("dare_ties", {"p": 0.5, "seed": 3}), ("sparse", {"k": 10}),
])
def test_merges_of_adapters_equal_merges_of_their_dense_deltas_bit_for_bit(
        models: dict[str, Path], method: str, params: dict[str, Any]) -> None:
    lazy = _merged_delta(method, models, dense=False, **params)
    dense = _merged_delta(method, models, dense=True, **params)
    assert lazy.keys() == dense.keys()
    for key in lazy:
        assert torch.equal(lazy[key], dense[key]), key
