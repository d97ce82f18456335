"""Where a PEFT adapter lives on disk and what its ``adapter_config.json`` says, typed and checked.

An adapter is a folder holding ``adapter_config.json`` and ``adapter_model.safetensors`` (or
``adapter_model.bin``), or one such weight file with ``adapter_config.json`` beside it. It is
recognised by the config (``peft_type``) or by LoRA tensor names, never by its values.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mergekit_dpt.errors import CheckpointError, MergekitDPTError

CONFIG_NAME = "adapter_config.json"
WEIGHT_NAMES = ("adapter_model.safetensors", "adapter_model.bin")
LORA_MARKERS = (".lora_A.", ".lora_B.", ".lora_embedding_A", ".lora_embedding_B")
MAX_CONFIG_BYTES = 10_000_000
# config fields that change what the weights mean; a LoRA that sets any of them is refused (name -> variant)
REFUSED_FIELDS = {
    "layer_replication": "layer replication",
    "trainable_token_indices": "trainable tokens",
    "target_parameters": "LoRA on nn.Parameter targets (target_parameters)",
    "alora_invocation_tokens": "activated LoRA (aLoRA)",
    "use_qalora": "QA-LoRA",
    "use_bdlora": "block-diagonal LoRA",
    "arrow_config": "Arrow routing",
    "megatron_config": "Megatron parallel LoRA",
}


@dataclass(frozen=True)
class AdapterFiles:
    """The files of one adapter: its config and its weight file."""

    root: Path  # what the user named (folder or weight file), for messages
    config: Path
    weights: Path


@dataclass(frozen=True)
class AdapterConfig:
    """The parts of a LoRA ``adapter_config.json`` that define the delta (the rest is kept in ``raw``)."""

    peft_type: str
    r: int
    lora_alpha: float
    use_rslora: bool = False
    fan_in_fan_out: bool = False
    use_dora: bool = False
    lora_bias: bool = False
    bias: str = "none"
    rank_pattern: dict[str, int] = field(default_factory=dict)
    alpha_pattern: dict[str, float] = field(default_factory=dict)
    target_modules: list[str] | str | None = None
    modules_to_save: list[str] | None = None
    base_model_name_or_path: str | None = None
    raw: dict[str, Any] = field(default_factory=dict)

    @property
    def variant(self) -> str:
        return "DoRA" if self.use_dora else ("rsLoRA" if self.use_rslora else "LoRA")

    def rank_alpha(self, module: str) -> tuple[int, float]:
        """The (r, alpha) of ``module`` (a base module name) under rank/alpha patterns, PEFT's matching:
        the first pattern key ``k`` for which ``(.*\\.)?(k)$`` matches the whole module name."""
        r = _pattern_value(self.rank_pattern, module, self.r)
        alpha = _pattern_value(self.alpha_pattern, module, self.lora_alpha)
        return int(r), float(alpha)

    def scaling(self, module: str, rank: int) -> float:
        """s = alpha / r, or alpha / sqrt(r) with ``use_rslora`` (``rank``: the rank the weights hold)."""
        alpha = self.rank_alpha(module)[1]
        return alpha / math.sqrt(rank) if self.use_rslora else alpha / rank


def _pattern_value(pattern: dict[str, Any], module: str, default: Any) -> Any:
    for key, value in pattern.items():
        if re.match(rf"(.*\.)?({key})$", module):
            return value
    return default


def find_files(path: str | os.PathLike[str]) -> AdapterFiles | None:
    """The config and weight file of an adapter at ``path``, or None when ``path`` is no adapter layout."""
    root = Path(os.fspath(path))
    if root.is_dir():
        config = root / CONFIG_NAME
        weights = next((root / n for n in WEIGHT_NAMES if (root / n).is_file()), None)
        if config.is_file() and weights is not None:
            return AdapterFiles(root, config, weights)
        return None
    if root.is_file() and root.name.lower().endswith((".safetensors", ".bin")):
        config = root.parent / CONFIG_NAME
        if config.is_file():
            return AdapterFiles(root, config, root)
    return None


def is_adapter(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a PEFT adapter (folder or weight file): an ``adapter_config.json`` with a
    ``peft_type`` next to the weights, or LoRA tensor names in them. Never raises, never reads values."""
    try:
        files = find_files(path)
    except OSError:
        return False
    if files is None:
        return False
    if files.weights.name in WEIGHT_NAMES and _quietly(_has_peft_type, files.config):
        return True
    return _quietly(_has_lora_names, files.weights)


def _quietly(check: Callable[[Path], bool], path: Path) -> bool:
    try:
        return check(path)
    except (OSError, ValueError, RecursionError, MergekitDPTError):
        return False


def _has_peft_type(config: Path) -> bool:
    from mergekit_dpt.io.jsonio import load_json
    from mergekit_dpt.io.rawio import read_small_file

    value = load_json(read_small_file(config, MAX_CONFIG_BYTES), f"{config} is not valid JSON")
    return isinstance(value, dict) and isinstance(value.get("peft_type"), str)


def _has_lora_names(weights: Path) -> bool:
    from mergekit_dpt.io import open_checkpoint

    with open_checkpoint(weights) as ckpt:
        return any(marker in key for key in ckpt.keys() for marker in LORA_MARKERS)


def read_config(files: AdapterFiles) -> AdapterConfig:
    """The typed config; a non-LoRA ``peft_type`` or a refused variant is a CheckpointError naming it."""
    from mergekit_dpt.io.jsonio import load_json
    from mergekit_dpt.io.rawio import read_small_file

    raw = load_json(read_small_file(files.config, MAX_CONFIG_BYTES), f"{files.config} is not valid JSON")
    if not isinstance(raw, dict):
        raise CheckpointError(f"{files.config} holds no JSON object; it is not a PEFT adapter config")
    peft_type = str(raw.get("peft_type", "LORA")).upper()
    if peft_type != "LORA":
        raise CheckpointError(
            f"{files.root}: adapter type {peft_type} ({files.config}) is not supported; only LoRA adapters "
            "(peft_type LORA, with rsLoRA, DoRA, rank/alpha patterns) can be read as task vectors. Merge it into "
            "its base with peft (merge_and_unload) and pass the full model instead"
        )
    for key, variant in REFUSED_FIELDS.items():
        if raw.get(key) not in (None, False, {}, []):
            raise CheckpointError(
                f"{files.root}: {variant} ({key}={raw[key]!r} in {files.config}) is not supported; merge the "
                "adapter into its base with peft (merge_and_unload) and pass the full model instead"
            )
    return _typed(raw, files)


def _typed(raw: dict[str, Any], files: AdapterFiles) -> AdapterConfig:
    try:
        r = int(raw.get("r", 8))
        alpha = float(raw.get("lora_alpha", 8))
        ranks = {str(k): int(v) for k, v in (raw.get("rank_pattern") or {}).items()}
        alphas = {str(k): float(v) for k, v in (raw.get("alpha_pattern") or {}).items()}
    except (TypeError, ValueError, AttributeError) as exc:
        raise CheckpointError(f"{files.config}: r, lora_alpha, rank_pattern or alpha_pattern is malformed "
                              f"({exc}); fix the adapter config") from None
    if r <= 0 or any(v <= 0 for v in ranks.values()):
        raise CheckpointError(f"{files.config}: ranks must be positive (r={r}, rank_pattern={ranks})")
    bias = str(raw.get("bias", "none"))
    if bias not in ("none", "all", "lora_only"):
        raise CheckpointError(f"{files.config}: unknown bias mode {bias!r}; PEFT knows none, all and lora_only")
    modules = raw.get("modules_to_save")
    return AdapterConfig(
        peft_type="LORA", r=r, lora_alpha=alpha, use_rslora=bool(raw.get("use_rslora", False)),
        fan_in_fan_out=bool(raw.get("fan_in_fan_out", False)), use_dora=bool(raw.get("use_dora", False)),
        lora_bias=bool(raw.get("lora_bias", False)), bias=bias, rank_pattern=ranks, alpha_pattern=alphas,
        target_modules=raw.get("target_modules"), modules_to_save=list(modules) if modules else None,
        base_model_name_or_path=raw.get("base_model_name_or_path"), raw=raw,
    )
