"""A PEFT adapter read as a task vector equals PEFT's merge_and_unload() minus the base, tensor by tensor."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch

from mergekit_dpt.adapters import ADAPTER_METADATA_KEY, is_adapter, open_adapter
from mergekit_dpt.errors import CheckpointError, KeyMismatchError, MergekitDPTError, ShapeMismatchError
from mergekit_dpt.io import open_checkpoint, save_file
from mergekit_dpt.taskvector import TaskVector
from tests.adapters.loras import make_adapter, merged_minus_base, save_base

pytest.importorskip("peft")

VARIANTS: dict[str, dict[str, Any]] = {
    "plain": {"r": 4, "lora_alpha": 8, "target_modules": ["q_proj", "v_proj", "down_proj"]},
    "rslora": {"r": 4, "lora_alpha": 6, "use_rslora": True, "target_modules": ["q_proj", "o_proj", "gate_proj"]},
    "patterns": {"r": 4, "lora_alpha": 8, "target_modules": ["q_proj", "k_proj", "up_proj"],
                 "rank_pattern": {"model.layers.1.self_attn.q_proj": 2, "up_proj": 6},
                 "alpha_pattern": {"k_proj": 3}},
    "embedding": {"r": 3, "lora_alpha": 5, "target_modules": ["embed_tokens", "q_proj"],
                  "modules_to_save": ["lm_head", "norm"], "bias": "lora_only"},
    "dora": {"r": 4, "lora_alpha": 8, "use_dora": True, "target_modules": ["q_proj", "down_proj"]},
}


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_base(tmp_path_factory.mktemp("base") / "base")


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_delta_equals_merge_and_unload_minus_base(base: Path, tmp_path: Path, variant: str) -> None:
    adapter = make_adapter(base, tmp_path / variant, **VARIANTS[variant])
    expected = merged_minus_base(base, adapter)
    with open_checkpoint(base) as ckpt, open_adapter(adapter, ckpt) as store:
        assert store.keys() == sorted(ckpt.keys())
        changed = [k for k in store.keys() if expected[k].abs().max() > 0]
        assert changed and set(changed) <= set(store.adapted_keys)
        for key in store.keys():
            delta = store.get_tensor(key)
            assert delta.dtype == torch.float32 and store.dtype(key) == torch.float32
            assert torch.allclose(delta, expected[key], rtol=0, atol=1e-5), key
        assert store.config.variant == {"rslora": "rsLoRA", "dora": "DoRA"}.get(variant, "LoRA")


def test_adapter_names_bin_weights_and_the_file_form(base: Path, tmp_path: Path) -> None:
    adapter = make_adapter(base, tmp_path / "named", adapter_name="mine", safe=False, r=2, lora_alpha=4,
                           target_modules=["v_proj"])
    weights = adapter / "mine" if (adapter / "mine").is_dir() else adapter
    assert (weights / "adapter_model.bin").is_file()
    expected = merged_minus_base(base, weights)
    assert is_adapter(weights) and is_adapter(weights / "adapter_model.bin")
    with open_checkpoint(base) as ckpt, open_adapter(weights / "adapter_model.bin", ckpt) as store:
        for key in store.adapted_keys:
            assert torch.allclose(store.get_tensor(key), expected[key], rtol=0, atol=1e-5)


def test_checkpoint_protocol(base: Path, tmp_path: Path) -> None:
    adapter = make_adapter(base, tmp_path / "a", **VARIANTS["plain"])
    with open_checkpoint(base) as ckpt, open_adapter(adapter, ckpt) as store:
        key = store.adapted_keys[0]
        full = store.get_tensor(key)
        buffer = torch.full((full.numel() + 5,), 7.0)
        assert torch.equal(store.get_tensor(key, out=buffer), full)
        assert torch.equal(store.read_range(key, 3, 11), full.reshape(-1)[3:11])
        untouched = "model.norm.weight"
        assert untouched not in store.adapted_keys and not store.get_tensor(untouched).any()
        assert store.info(key).shape == ckpt.shape(key) and store.info(key).dtype == torch.float32
        assert store.num_params() == sum(ckpt.info(k).numel for k in ckpt.keys())
        assert store.aliases == {} and store.files == [adapter / "adapter_model.safetensors",
                                                       adapter / "adapter_config.json"]
        record = json.loads(store.metadata()[ADAPTER_METADATA_KEY])
        assert record["r"] == 4 and record["variant"] == "LoRA"
        first = (store.fingerprint(), store.header_sha256())
        with pytest.raises(KeyMismatchError, match="no floating tensor"):
            store.get_tensor("nope")
        vector = TaskVector.from_store(store)
        assert torch.equal(vector[key], full)
    with open_checkpoint(base) as ckpt, open_adapter(adapter, ckpt) as again:
        assert (again.fingerprint(), again.header_sha256()) == first


def test_is_adapter_by_config_and_names(base: Path, tmp_path: Path) -> None:
    assert not is_adapter(base) and not is_adapter(base / "model.safetensors")
    assert not is_adapter(tmp_path / "missing")
    plain = tmp_path / "plain"
    plain.mkdir()
    save_file({"w": torch.ones(2)}, plain / "model.safetensors")
    (plain / "adapter_config.json").write_text("{}")
    assert not is_adapter(plain) and not is_adapter(plain / "model.safetensors")  # no peft_type, no LoRA names
    adapter = make_adapter(base, tmp_path / "broken", **VARIANTS["plain"])
    (adapter / "adapter_config.json").write_text("{not json")
    assert is_adapter(adapter)  # its LoRA names say so; opening it says what is wrong
    with open_checkpoint(base) as ckpt, pytest.raises(CheckpointError, match=r"adapter_config\.json is not valid JSON"):
        open_adapter(adapter, ckpt)


def _rewrite(adapter: Path, change: Any) -> Path:
    """The adapter with its tensors changed by ``change(dict)`` (written in place)."""
    with open_checkpoint(adapter / "adapter_model.safetensors") as ckpt:
        tensors = {k: ckpt.get_tensor(k) for k in ckpt.keys()}
    (adapter / "adapter_model.safetensors").unlink()
    save_file(change(tensors), adapter / "adapter_model.safetensors")
    return adapter


def _renamed(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k.replace("layers.1.self_attn.q_proj", "layers.1.self_attn.qq_proj"): v for k, v in tensors.items()}


def _dropped_b(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v for k, v in tensors.items() if "layers.0.self_attn.v_proj.lora_B" not in k}


def _loha(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {**tensors, "base_model.model.model.layers.0.self_attn.q_proj.hada_w1_a": torch.ones(2, 2)}


@pytest.mark.parametrize(("change", "error", "tensor"), [
    (_renamed, CheckpointError, "layers.1.self_attn.qq_proj"),
    (_dropped_b, CheckpointError, "layers.0.self_attn.v_proj.lora_A"),
    (_loha, CheckpointError, "hada_w1_a"),
])
def test_bad_tensors_are_errors_naming_adapter_tensor_and_base(base: Path, tmp_path: Path, change: Any,
                                                               error: type[Exception], tensor: str) -> None:
    adapter = _rewrite(make_adapter(base, tmp_path / "bad", **VARIANTS["plain"]), change)
    with open_checkpoint(base) as ckpt, pytest.raises(error) as caught:
        open_adapter(adapter, ckpt)
    assert str(adapter) in str(caught.value) and tensor in str(caught.value)


def test_shape_mismatch_names_the_base(tmp_path: Path) -> None:
    small, wide = save_base(tmp_path / "small"), save_base(tmp_path / "wide", hidden=24)
    adapter = make_adapter(small, tmp_path / "a", **VARIANTS["plain"])
    with open_checkpoint(wide) as ckpt, pytest.raises(ShapeMismatchError) as caught:
        open_adapter(adapter, ckpt)
    message = str(caught.value)
    assert str(adapter) in message and str(wide) in message and "lora_A" in message


@pytest.mark.parametrize(("field", "value", "named"), [
    ("peft_type", "LOHA", "LOHA"), ("peft_type", "VERA", "VERA"), ("layer_replication", [[0, 1]], "replication"),
    ("r", 3, "rank 4"),
])
def test_refused_configs(base: Path, tmp_path: Path, field: str, value: Any, named: str) -> None:
    adapter = make_adapter(base, tmp_path / "a", **VARIANTS["plain"])
    config = json.loads((adapter / "adapter_config.json").read_text())
    (adapter / "adapter_config.json").write_text(json.dumps({**config, field: value}))
    with open_checkpoint(base) as ckpt, pytest.raises(MergekitDPTError, match=named) as caught:
        open_adapter(adapter, ckpt)
    assert str(adapter) in str(caught.value)


def test_not_an_adapter(base: Path) -> None:
    with open_checkpoint(base) as ckpt, pytest.raises(CheckpointError, match="is not a PEFT adapter"):
        open_adapter(base, ckpt)


@pytest.mark.parametrize("extra", [{"bias": "all"}, {"lora_bias": True}, {"use_dora": True}])
def test_gpt2_fan_in_fan_out_and_biases(tmp_path: Path, extra: dict[str, Any]) -> None:
    from transformers import GPT2Config, GPT2LMHeadModel

    torch.manual_seed(0)
    config = GPT2Config(vocab_size=40, n_positions=16, n_embd=16, n_layer=2, n_head=2)
    GPT2LMHeadModel(config).save_pretrained(tmp_path / "gpt2", safe_serialization=True)
    adapter = tmp_path / "a"
    from peft import LoraConfig, PeftModel, get_peft_model

    model = get_peft_model(GPT2LMHeadModel.from_pretrained(tmp_path / "gpt2"), LoraConfig(
        r=2, lora_alpha=3, target_modules=["c_attn", "c_fc"], fan_in_fan_out=True, init_lora_weights=False,
        **extra))
    with torch.no_grad():
        for name, param in model.named_parameters():
            if "bias" in name or "magnitude" in name:
                param.add_(0.1 * torch.randn_like(param))  # bias="all" trains every bias, lora_bias lora_B's
    model.save_pretrained(adapter)
    fresh = GPT2LMHeadModel.from_pretrained(tmp_path / "gpt2")
    before = {k: v.detach().clone() for k, v in fresh.state_dict().items()}
    merged = PeftModel.from_pretrained(fresh, adapter).merge_and_unload().state_dict()
    with open_checkpoint(tmp_path / "gpt2") as ckpt, open_adapter(adapter, ckpt) as store:
        assert any(k.endswith(".bias") for k in store.adapted_keys) != bool(extra.get("use_dora"))
        for key in store.keys():
            assert torch.allclose(store.get_tensor(key), merged[key] - before[key], rtol=0, atol=1e-5), key


def test_conv_lora_on_a_custom_module(tmp_path: Path) -> None:
    from peft import LoraConfig, PeftModel, get_peft_model

    class Net(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.conv = torch.nn.Conv2d(3, 8, 3)
            self.head = torch.nn.Linear(8, 4)

    torch.manual_seed(0)
    net = Net()
    save_file(dict(net.state_dict()), tmp_path / "base.safetensors")
    model = get_peft_model(net, LoraConfig(r=2, lora_alpha=5, target_modules=["conv", "head"],
                                           init_lora_weights=False))
    model.save_pretrained(tmp_path / "a")
    fresh = Net()
    with open_checkpoint(tmp_path / "base.safetensors") as ckpt:
        fresh.load_state_dict({k: ckpt.get_tensor(k) for k in ckpt.keys()})
        before = {k: v.detach().clone() for k, v in fresh.state_dict().items()}
        merged = PeftModel.from_pretrained(fresh, tmp_path / "a").merge_and_unload().state_dict()
        with open_adapter(tmp_path / "a", ckpt) as store:
            assert store.adapted_keys == ["conv.weight", "head.weight"]
            for key in store.keys():
                assert torch.allclose(store.get_tensor(key), merged[key] - before[key], rtol=0, atol=1e-5), key


def test_adapter_names_inside_tensor_names(base: Path, tmp_path: Path) -> None:
    adapter = make_adapter(base, tmp_path / "a", **VARIANTS["plain"])
    expected = merged_minus_base(base, adapter)

    def named(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return {k.replace(".lora_A.weight", ".lora_A.task1.weight").replace(".lora_B.weight", ".lora_B.task1.weight"):
                v for k, v in tensors.items()}

    _rewrite(adapter, named)
    with open_checkpoint(base) as ckpt, open_adapter(adapter, ckpt) as store:
        for key in store.keys():
            assert torch.allclose(store.get_tensor(key), expected[key], rtol=0, atol=1e-5), key
        first, second = store.adapted_keys[:2]
        whole = store.get_tensor(first).reshape(-1)
        assert torch.equal(store.read_range(second, 0, 4), store.get_tensor(second).reshape(-1)[:4])
        assert torch.equal(store.read_range(first, 5, 9), whole[5:9])  # after another key: formed again
        assert not store.read_range("model.norm.weight", 0, 3).any()

    def two(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return {(k.replace(".task1.", ".task2.") if "layers.1." in k else k): v for k, v in tensors.items()}

    _rewrite(adapter, two)
    with open_checkpoint(base) as ckpt, pytest.raises(CheckpointError, match="several adapters"):
        open_adapter(adapter, ckpt)
