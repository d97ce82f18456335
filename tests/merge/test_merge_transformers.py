"""A merged Hugging Face folder loads in transformers (skipped when transformers is not installed)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest
import torch

from mergekit_dpt.io import open_checkpoint, save_file
from mergekit_dpt.merge import write_merge


def _tiny_llama(folder: Path, **config: int) -> Any:
    """A seeded LlamaForCausalLM saved as a Hugging Face folder; returns the transformers module."""
    transformers = pytest.importorskip("transformers")
    torch.manual_seed(0)
    transformers.LlamaForCausalLM(transformers.LlamaConfig(**config)).save_pretrained(folder, safe_serialization=True)
    return transformers


@pytest.mark.slow
def test_llama_folder_round_trip(tmp_path: Path) -> None:
    transformers = _tiny_llama(tmp_path / "base", hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                               num_attention_heads=4, num_key_value_heads=4, vocab_size=100)
    with open_checkpoint(tmp_path / "base") as base:
        weights = {k: base.get_tensor(k) for k in base.keys()}
    for seed in (1, 2):
        shutil.copytree(tmp_path / "base", tmp_path / f"ft{seed}", ignore=shutil.ignore_patterns("*.safetensors"))
        gen = torch.Generator().manual_seed(seed)
        save_file({k: v + 0.01 * torch.randn(v.shape, generator=gen) for k, v in weights.items()},
                  tmp_path / f"ft{seed}" / "model.safetensors", {"format": "pt"})
    write_merge("ties", tmp_path / "base", [tmp_path / "ft1", tmp_path / "ft2"], tmp_path / "merged",
                max_shard_size="20KB", k=20, scope="tensor")
    assert (tmp_path / "merged" / "config.json").is_file()
    assert (tmp_path / "merged" / "model.safetensors.index.json").is_file()
    model = transformers.LlamaForCausalLM.from_pretrained(tmp_path / "merged")
    with open_checkpoint(tmp_path / "merged") as merged:
        name = "model.layers.0.mlp.down_proj.weight"
        assert torch.equal(model.state_dict()[name], merged.get_tensor(name))
    assert model(torch.tensor([[1, 2, 3]])).logits.shape == (1, 3, 100)
    auto, info = transformers.AutoModelForCausalLM.from_pretrained(tmp_path / "merged", output_loading_info=True)
    assert not info["missing_keys"] and not info["unexpected_keys"], info
    assert torch.isfinite(auto(torch.tensor([[4, 5]])).logits).all()


@pytest.mark.slow
def test_a_cast_says_its_dtype_in_config_json(tmp_path: Path) -> None:
    """--dtype bfloat16 into a folder: config.json says bfloat16, so from_pretrained keeps bf16 tensors."""
    transformers = _tiny_llama(tmp_path / "base", hidden_size=16, intermediate_size=32, num_hidden_layers=1,
                               num_attention_heads=2, num_key_value_heads=2, vocab_size=50)
    shutil.copytree(tmp_path / "base", tmp_path / "ft")
    write_merge("task_arithmetic", tmp_path / "base", [tmp_path / "ft"], tmp_path / "bf16", dtype="bfloat16")
    written = json.loads((tmp_path / "bf16" / "config.json").read_text())
    source = json.loads((tmp_path / "base" / "config.json").read_text())
    keys = [k for k in ("torch_dtype", "dtype") if k in source]
    assert keys and all(written[k] == "bfloat16" for k in keys)
    assert {k: v for k, v in written.items() if k not in keys} == {k: v for k, v in source.items() if k not in keys}
    model, info = transformers.AutoModelForCausalLM.from_pretrained(tmp_path / "bf16", output_loading_info=True)
    assert not info["missing_keys"] and not info["unexpected_keys"]
    assert next(model.parameters()).dtype == torch.bfloat16
    assert json.loads((tmp_path / "base" / "config.json").read_text()) == source  # the input is untouched
