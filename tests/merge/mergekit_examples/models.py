"""Tiny local models for the mergekit example fixtures (built with transformers, no hub).

Every fixture names models by a short name (``orca``, ``platypus``, ...); :func:`build_models`
writes one Hugging Face folder per name under a folder, each from its own seed: Llama models are
perturbations of ``llama2``, Mistral models (names starting with ``mistral`` or ``bio``) of
``mistral-base``. ``hidden`` and ``vocab`` scale them up for the benchmark.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

LLAMA = ("llama2", "orca", "platypus", "wizardlm", "wizardmath")
MISTRAL = ("mistral-base", "mistral-instruct", "biomistral")
NAMES = LLAMA + MISTRAL
LAYERS = 6


def _family(name: str) -> str:
    return "mistral" if name.startswith(("mistral", "bio")) else "llama"


def _config(family: str, layers: int, hidden: int, vocab: int) -> Any:
    from transformers import LlamaConfig, MistralConfig

    common = dict(vocab_size=vocab, hidden_size=hidden, intermediate_size=4 * hidden, num_hidden_layers=layers,
                  num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=32, tie_word_embeddings=False)
    return MistralConfig(sliding_window=None, **common) if family == "mistral" else LlamaConfig(**common)


def build_models(folder: Path, names: tuple[str, ...] = NAMES, layers: int = LAYERS, hidden: int = 16,
                 vocab: int = 64) -> dict[str, Path]:
    """One seeded model folder per name (float32 safetensors with config.json)."""
    import torch
    from transformers import AutoModelForCausalLM

    bases: dict[str, dict[str, torch.Tensor]] = {}
    out = {}
    for i, name in enumerate(names):
        family = _family(name)
        config = _config(family, layers, hidden, vocab)
        if family not in bases:
            torch.manual_seed(0)
            bases[family] = AutoModelForCausalLM.from_config(config).state_dict()
        gen = torch.Generator().manual_seed(100 + NAMES.index(name) if name in NAMES else 100 + i)
        base = bases[family]
        shared = name in ("llama2", "mistral-base")
        state = {k: v if shared else v + 0.3 * v.abs().mean() * torch.randn(v.shape, generator=gen)
                 for k, v in base.items()}
        model = AutoModelForCausalLM.from_config(config)
        model.load_state_dict(state)
        out[name] = folder / name
        model.save_pretrained(out[name], safe_serialization=True)
    return out
