"""BASE+ADAPTER models (mergekit's ``model: base+lora``): their delta against a merge base and their weights."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import pytest
import torch

from mergekit_dpt.adapters import open_adapter
from mergekit_dpt.buffers import Buffers
from mergekit_dpt.errors import CheckpointError, ShapeMismatchError
from mergekit_dpt.io import open_checkpoint, save_file
from mergekit_dpt.merge import merge
from mergekit_dpt.taskvector.adapted import AdaptedDelta, AdaptedModel, adapted_delta, open_adapted, split_adapted
from mergekit_dpt.taskvector.deltas import StoredDelta
from mergekit_dpt.taskvector.loading import load_inputs
from tests.adapters.loras import load_base, make_adapter, save_base

pytest.importorskip("peft")
TARGETS = {"r": 4, "lora_alpha": 8, "target_modules": ["q_proj", "v_proj", "down_proj"]}


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("adapted")
    base = save_base(root / "base", seed=0)
    other = save_base(root / "other", seed=5)  # the same architecture, other weights: the adapter's own base
    shutil.copytree(base, root / "copy")  # the merge base under another path
    return {"base": base, "other": other, "copy": root / "copy",
            "on_base": make_adapter(base, root / "on_base", seed=1, **TARGETS),
            "on_other": make_adapter(other, root / "on_other", seed=2, **TARGETS)}


def _peft_weights(base: Path, adapter: Path) -> dict[str, torch.Tensor]:
    from peft import PeftModel

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        merged = PeftModel.from_pretrained(load_base(base), adapter).merge_and_unload()
    return {k: v.detach().float() for k, v in merged.state_dict().items()}


def test_split_adapted(models: dict[str, Path], tmp_path: Path) -> None:
    assert split_adapted(f"{models['base']}+{models['on_base']}") == AdaptedModel(str(models["base"]),
                                                                                  str(models["on_base"]))
    assert split_adapted(str(models["base"])) is None
    plus = tmp_path / "a+b.safetensors"
    save_file({"w": torch.zeros(2)}, plus)
    assert split_adapted(str(plus)) is None  # an existing path with '+' stays a path
    with pytest.raises(CheckpointError, match="not a PEFT adapter"):
        split_adapted(f"{models['base']}+{models['other']}")
    with pytest.raises(CheckpointError, match="two paths"):
        split_adapted(f"{models['base']}+")


@pytest.mark.parametrize("same", ["base", "copy"])
def test_same_base_is_the_adapter_itself(models: dict[str, Path], same: str) -> None:
    with open_checkpoint(models["base"]) as merge_base, open_adapter(models["on_base"], merge_base) as store:
        source = adapted_delta(merge_base, AdaptedModel(str(models[same]), str(models["on_base"])))
        assert isinstance(source, StoredDelta)  # same file or same content: no detour through the weights
        for key in source.keys():
            assert torch.equal(source.value(key), store.get_tensor(key)), key
        source.close()


def test_other_base_delta_is_weights_minus_merge_base(models: dict[str, Path]) -> None:
    model = AdaptedModel(str(models["other"]), str(models["on_other"]))
    expected = _peft_weights(models["other"], models["on_other"])
    with open_checkpoint(models["base"]) as merge_base, open_checkpoint(models["other"]) as other, \
            open_adapter(models["on_other"], other) as lora:
        source = adapted_delta(merge_base, model)
        assert isinstance(source, AdaptedDelta) and source.finetuned is None
        assert source.keys() == sorted(merge_base.keys())
        buffers = Buffers()
        for key in source.keys():
            exact = (other.get_tensor(key) - merge_base.get_tensor(key)) + lora.get_tensor(key)
            value = source.value(key)
            assert torch.equal(value, exact), key
            assert torch.allclose(value, expected[key] - merge_base.get_tensor(key), rtol=0, atol=1e-5), key
            assert torch.equal(source.read_into(key, buffers), exact), key
            flat_base = merge_base.get_tensor(key).reshape(-1)
            out = torch.empty(value.numel())
            assert torch.equal(source.delta_into(key, out, flat_base), exact.reshape(-1)), key
            stop = min(7, value.numel())
            assert torch.equal(source.read_range(key, 2, stop, merge_base), exact.reshape(-1)[2:stop]), key
        assert set(map(str, source.files())) >= {str(models["on_other"] / "adapter_config.json")}
        source.close()


def test_open_adapted_is_the_full_model(models: dict[str, Path]) -> None:
    expected = _peft_weights(models["other"], models["on_other"])
    model = AdaptedModel(str(models["other"]), str(models["on_other"]))
    with open_adapted(model) as store, open_checkpoint(models["other"]) as other, \
            open_adapter(models["on_other"], other) as lora:
        assert store.keys() == other.keys() and store.path == model.label
        for key in store.keys():
            weights = store.get_tensor(key)
            assert weights.dtype == other.dtype(key)
            assert torch.equal(weights, other.get_tensor(key) + lora.get_tensor(key)), key
            assert torch.allclose(weights, expected[key], rtol=0, atol=1e-5), key
            stop = min(5, weights.numel())
            assert torch.equal(store.read_range(key, 1, stop), weights.reshape(-1)[1:stop]), key
        assert store.fingerprint() not in (None, other.fingerprint())


def test_merge_takes_adapted_models_as_inputs_and_base(models: dict[str, Path]) -> None:
    on_other = AdaptedModel(str(models["other"]), str(models["on_other"]))
    on_base = AdaptedModel(str(models["base"]), str(models["on_base"]))
    theirs = _peft_weights(models["other"], models["on_other"])
    ours = _peft_weights(models["base"], models["on_base"])
    with merge("task_arithmetic", str(models["base"]), [on_other, on_base], weights=[0.5, 0.25]) as result:
        merged = result.to_dict()
    with open_checkpoint(models["base"]) as base:
        for key in base.keys():
            b = base.get_tensor(key)
            want = b + 0.5 * (theirs[key] - b) + 0.25 * (ours[key] - b)
            assert torch.allclose(merged[key], want, rtol=0, atol=1e-5), key
    with merge("linear", None, [on_other, str(models["base"])]) as result:  # an adapted model as reference
        mean = result.to_dict()
    with open_checkpoint(models["base"]) as base:
        for key in base.keys():
            assert torch.allclose(mean[key], (theirs[key] + base.get_tensor(key)) / 2, rtol=0, atol=1e-5), key


def test_adapted_input_needs_a_base(models: dict[str, Path]) -> None:
    with pytest.raises(CheckpointError, match="needs the merge base"):
        load_inputs([AdaptedModel(str(models["base"]), str(models["on_base"]))], task_vectors=True)


def test_adapter_on_a_base_of_other_shapes_is_refused(models: dict[str, Path], tmp_path: Path) -> None:
    wide = save_base(tmp_path / "wide", hidden=32)
    model = AdaptedModel(str(wide), str(make_adapter(wide, tmp_path / "lora", **TARGETS)))
    with pytest.raises(ShapeMismatchError, match=r"wide\+"):
        load_inputs([model], base=str(models["base"]))
