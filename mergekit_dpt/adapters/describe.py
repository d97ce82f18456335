"""What ``dptmerge inspect`` shows for a PEFT adapter: its config and the base tensors it adapts.

Read from the config and the weight file's header only; no base is needed (the names are mapped as
:mod:`mergekit_dpt.adapters.names` maps them, without checking them against a base).
"""

from __future__ import annotations

import os
import re
from typing import Any

from mergekit_dpt.adapters.config import find_files, read_config
from mergekit_dpt.adapters.names import EMBEDDING_NAME, LORA_NAME, MAGNITUDE_NAME, PREFIX, SAVED_NAME
from mergekit_dpt.errors import CheckpointError

CONFIG_FIELDS = ("peft_type", "r", "lora_alpha", "use_rslora", "use_dora", "fan_in_fan_out", "bias", "lora_bias",
                 "target_modules", "modules_to_save", "rank_pattern", "alpha_pattern", "base_model_name_or_path")


def describe_adapter(path: str | os.PathLike[str]) -> dict[str, Any]:
    """``{"path", "format": "peft-lora", "files", "variant", "config": {...}, "num_params", "modules": [...]}``;
    each module row: ``{"base_tensor", "kind", "rank", "scale"}`` (kind: lora, embedding_lora, dora,
    lora_bias, full, or several joined by "+")."""
    from mergekit_dpt.io import open_checkpoint

    files = find_files(path)
    if files is None:
        raise CheckpointError(f"{os.fspath(path)} is not a PEFT adapter folder or weight file")
    config = read_config(files)
    rows: dict[str, dict[str, Any]] = {}
    with open_checkpoint(files.weights) as ckpt:
        for name in ckpt.keys():
            key, kind, module = _target(name)
            row = rows.setdefault(key, {"base_tensor": key, "kind": "", "rank": None, "scale": None})
            if kind in ("lora", "embedding_lora") and ckpt.shape(name) and _is_a(name):
                rank = ckpt.shape(name)[0]
                row["rank"], row["scale"] = rank, config.scaling(module, rank)
            row["kind"] = "+".join(sorted({*filter(None, row["kind"].split("+")), kind}))
        num_params = ckpt.num_params()
    return {
        "path": str(files.root), "format": "peft-lora", "files": [str(files.weights), str(files.config)],
        "variant": config.variant, "config": {k: config.raw.get(k) for k in CONFIG_FIELDS},
        "num_params": num_params, "modules": [rows[k] for k in sorted(rows)],
    }


def _is_a(name: str) -> bool:
    return ".lora_A." in name or ".lora_embedding_A" in name


def _target(name: str) -> tuple[str, str, str]:
    """(base tensor, kind, module) of one adapter tensor name."""
    inner = name[len(PREFIX):] if name.startswith(PREFIX) else name
    kinds: tuple[tuple[re.Pattern[str], str], ...] = ((LORA_NAME, "lora"), (EMBEDDING_NAME, "embedding_lora"),
                                                      (MAGNITUDE_NAME, "dora"))
    for pattern, kind in kinds:
        match = pattern.match(inner)
        if match:
            module = match.group("module")
            if kind == "lora" and match.group("param") == "bias":
                return f"{module}.bias", "lora_bias", module
            return f"{module}.weight", kind, module
    saved = SAVED_NAME.match(inner)
    if saved:
        return f"{saved.group('module')}.{saved.group('param')}", "full", saved.group("module")
    return inner, "full", inner.rpartition(".")[0]
