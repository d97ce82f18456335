"""Tiny local models for the mergekit example fixtures (built with transformers, no hub).

Every fixture names models by a short name (``orca``, ``platypus``, ...); :func:`build_models`
writes one Hugging Face folder per name under a folder, each from its own seed: Llama models are
perturbations of ``llama2``, Mistral models (names starting with ``mistral`` or ``bio``) of
``mistral-base``, Phi-2 models (``PhiForCausalLM``, names starting with ``phi``) of ``phi2``.
``hidden`` and ``vocab`` scale them up for the benchmark.

Each folder also holds a WordLevel ``tokenizer.json`` (built with ``tokenizers``). Most models share
one vocabulary, ``<unk>, w1, w2, ...``; two Llama models have their own (:func:`tokens_of`), with
their embedding and LM-head rows in their own token order:

* ``chatml``: ``<unk>``, the shared words but the last three in reverse order, then ``<|im_start|>``,
  ``<|im_end|>``, ``<|x|>`` (it lacks the last three shared words);
* ``hermes``: ``<unk>``, the shared words but the last two, then ``<|im_start|>``, ``<|im_end|>``.

A name ``lora-MODEL`` is a PEFT LoRA adapter of MODEL (rank 4 on ``q_proj``, ``v_proj``, ``up_proj``,
random A and B so that its delta is non-zero; built with ``peft``), for ``model: MODEL+lora-MODEL``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

LLAMA = ("llama2", "orca", "platypus", "wizardlm", "wizardmath")
MISTRAL = ("mistral-base", "mistral-instruct", "biomistral")
OWN_VOCAB = ("chatml", "hermes")  # Llama models with their own tokenizers
PHI = ("phi2", "phi2-a", "phi2-b")
NAMES = LLAMA + MISTRAL + OWN_VOCAB + PHI  # (in this order: the seeds of the older fixtures stay)
SHARED = ("llama2", "mistral-base", "phi2")  # the unperturbed base of each family
LAYERS = 6
VOCAB_TENSORS = ("model.embed_tokens.weight", "lm_head.weight", "lm_head.bias")


def _family(name: str) -> str:
    if name.startswith("phi"):
        return "phi"
    return "mistral" if name.startswith(("mistral", "bio")) else "llama"


def _config(family: str, layers: int, hidden: int, vocab: int) -> Any:
    from transformers import LlamaConfig, MistralConfig, PhiConfig

    common = dict(vocab_size=vocab, hidden_size=hidden, intermediate_size=4 * hidden, num_hidden_layers=layers,
                  num_attention_heads=4, max_position_embeddings=32, tie_word_embeddings=False)
    if family == "phi":
        return PhiConfig(**common)
    if family == "mistral":
        return MistralConfig(sliding_window=None, num_key_value_heads=2, **common)
    return LlamaConfig(num_key_value_heads=2, **common)


def tokens_of(name: str, vocab: int) -> list[str]:
    """The tokens of ``name``'s tokenizer, by id."""
    words = ["<unk>"] + [f"w{i}" for i in range(1, vocab)]
    if name == "chatml":
        return [words[0], *reversed(words[1:-3]), "<|im_start|>", "<|im_end|>", "<|x|>"]
    if name == "hermes":
        return [*words[:-2], "<|im_start|>", "<|im_end|>"]
    return words


def write_tokenizer(folder: Path, tokens: list[str]) -> None:
    """A WordLevel tokenizer.json (and a tokenizer_config.json) with ``tokens`` at ids 0, 1, ..."""
    from tokenizers import Tokenizer, models, pre_tokenizers

    tok = Tokenizer(models.WordLevel({t: i for i, t in enumerate(tokens)}, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    tok.save(str(folder / "tokenizer.json"))
    (folder / "tokenizer_config.json").write_text(json.dumps(
        {"tokenizer_class": "PreTrainedTokenizerFast", "unk_token": "<unk>", "model_max_length": 32}))


def _reorder(state: dict[str, Any], tokens: list[str], vocab: int) -> dict[str, Any]:
    """Rows of the vocabulary tensors in ``tokens``' order: a shared word keeps its shared row, each new
    token takes the row of a shared word the model lacks."""
    import torch

    shared = tokens_of("llama2", vocab)
    spare = iter(i for i, t in enumerate(shared) if t not in tokens)
    rows = torch.tensor([shared.index(t) if t in shared else next(spare) for t in tokens])
    return {k: (v[rows].clone() if k in VOCAB_TENSORS else v) for k, v in state.items()}


def _scale(v: Any) -> float:
    """The perturbation's scale: the tensor's mean magnitude (0.02 for an all-zero tensor, Phi's LM-head bias)."""
    mean = float(v.abs().mean())
    return mean if mean > 0 else 0.02


def build_adapter(folder: Path, model: Path, seed: int = 7) -> Path:
    """A PEFT LoRA adapter of the model folder ``model``, saved in ``folder`` (seeded, non-zero delta)."""
    import peft
    import torch
    from transformers import AutoModelForCausalLM

    torch.manual_seed(seed)  # peft draws A and B from the global generator
    config = peft.LoraConfig(r=4, lora_alpha=8, target_modules=["q_proj", "v_proj", "up_proj"],
                             init_lora_weights=False)
    peft.get_peft_model(AutoModelForCausalLM.from_pretrained(model), config).save_pretrained(folder)
    return folder


def build_models(folder: Path, names: tuple[str, ...] = NAMES, layers: int = LAYERS, hidden: int = 16,
                 vocab: int = 64) -> dict[str, Path]:
    """One seeded model folder per name (float32 safetensors with config.json and tokenizer.json);
    ``lora-MODEL`` names are adapters of MODEL (built after the models, MODEL built if not named)."""
    import torch
    from transformers import AutoModelForCausalLM

    adapters = [n for n in names if n.startswith("lora-")]
    names = tuple(dict.fromkeys([n for n in names if n not in adapters] + [n.removeprefix("lora-") for n in adapters]))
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
        state = {k: v if name in SHARED else v + 0.3 * _scale(v) * torch.randn(v.shape, generator=gen)
                 for k, v in base.items()}
        tokens = tokens_of(name, vocab)
        if tokens != tokens_of("llama2", vocab):
            state = _reorder(state, tokens, vocab)
        model = AutoModelForCausalLM.from_config(config)
        model.load_state_dict(state)
        out[name] = folder / name
        model.save_pretrained(out[name], safe_serialization=True)
        write_tokenizer(out[name], tokens)
    for name in adapters:
        out[name] = build_adapter(folder / name, out[name.removeprefix("lora-")])
    return out
