"""Builders for the adapter tests: a tiny local LlamaForCausalLM and PEFT adapters with non-zero B."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import torch

VOCAB, HIDDEN = 48, 16


def tiny_llama(seed: int = 0, hidden: int = HIDDEN) -> Any:
    from transformers import LlamaConfig, LlamaForCausalLM

    config = LlamaConfig(vocab_size=VOCAB, hidden_size=hidden, intermediate_size=2 * hidden, num_hidden_layers=2,
                         num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=32,
                         tie_word_embeddings=False)
    torch.manual_seed(seed)
    return LlamaForCausalLM(config).eval()


def save_base(folder: Path, seed: int = 0, hidden: int = HIDDEN) -> Path:
    tiny_llama(seed, hidden).save_pretrained(folder, safe_serialization=True)
    return folder


def load_base(folder: Path) -> Any:
    from transformers import LlamaForCausalLM

    return LlamaForCausalLM.from_pretrained(folder).eval()


def make_adapter(base_folder: Path, folder: Path, seed: int = 1, adapter_name: str = "default",
                 safe: bool = True, perturb_magnitude: bool = False, **config: Any) -> Path:
    """An adapter made by get_peft_model with random (non-zero) A and B, saved by PEFT itself."""
    from peft import LoraConfig, get_peft_model

    torch.manual_seed(seed)
    model = get_peft_model(load_base(base_folder), LoraConfig(init_lora_weights=False, **config),
                           adapter_name=adapter_name)
    with torch.no_grad():
        for name, param in model.named_parameters():
            if "lora_" in name or "modules_to_save" in name:
                param.add_(0.05 * torch.randn_like(param))  # modules_to_save and magnitudes change too
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.save_pretrained(folder, safe_serialization=safe)
    return folder


def merged_minus_base(base_folder: Path, adapter: Path) -> dict[str, torch.Tensor]:
    """PEFT's own answer: merge_and_unload() of the loaded adapter, minus the base."""
    from peft import PeftModel

    base = load_base(base_folder)
    before = {k: v.detach().clone() for k, v in base.state_dict().items()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        merged = PeftModel.from_pretrained(base, adapter).merge_and_unload().state_dict()
    return {k: merged[k].float() - before[k].float() for k in before}


def load_peft_strict(base_folder: Path, adapter: Path) -> Any:
    """PeftModel.from_pretrained that fails on any missing or unexpected adapter key."""
    from peft import PeftModel

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = PeftModel.from_pretrained(load_base(base_folder), adapter)
    keys = [str(w.message) for w in caught if "missing" in str(w.message).lower()
            or "unexpected" in str(w.message).lower()]
    assert not keys, keys
    return model.eval()
