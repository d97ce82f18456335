"""Our TOML recipe format (paths relative to the recipe's folder); see :mod:`mergekit_dpt.merge.recipes`."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge.recipes.common import Recipe
from mergekit_dpt.merge.recipes.common import unknown_keys as _unknown

TOML_KEYS = ("method", "base", "base_adapter", "output", "dtype", "seed", "max_shard_size", "include", "exclude",
             "allow_missing", "allow_nonfinite", "task_vectors", "parameters", "inputs")
TOML_INPUT_KEYS = ("path", "name", "weight", "mask", "adapter")
OPTION_KEYS = ("output", "dtype", "seed", "max_shard_size", "include", "exclude", "allow_missing", "allow_nonfinite",
               "task_vectors")


def _toml() -> Any:
    if sys.version_info >= (3, 11):
        import tomllib

        return tomllib
    try:
        import tomli  # type: ignore[import-not-found]
    except ImportError:
        raise ParameterError("reading TOML recipes on Python 3.10 needs tomli: pip install tomli") from None
    return tomli


def parse_toml(text: str, folder: Path, label: str = "<recipe>") -> Recipe:
    toml = _toml()
    try:
        doc = toml.loads(text)
    except toml.TOMLDecodeError as exc:
        raise ParameterError(f"{label} is not valid TOML: {exc}") from exc
    _unknown(doc, TOML_KEYS, label)
    if not isinstance(doc.get("method"), str):
        raise ParameterError(f"{label}: 'method' (a method name) is required")
    items = doc.get("inputs")
    if not isinstance(items, list) or not items:
        raise ParameterError(f"{label}: give the inputs as [[inputs]] tables with a 'path'")
    resolve = _resolver(folder)
    inputs, names, weights, masks, adapters = [], [], [], {}, {}
    for i, item in enumerate(items):
        where = f"{label}: inputs[{i}]"
        if not isinstance(item, dict) or not isinstance(item.get("path"), str):
            raise ParameterError(f"{where} needs a 'path'")
        _unknown(item, TOML_INPUT_KEYS, where)
        path = resolve(item["path"])
        names.append(item.get("name"))
        weights.append(item.get("weight", 1.0))
        if "mask" in item:
            masks[str(i + 1)] = resolve(item["mask"])
        if "adapter" in item:  # the input is path with this PEFT LoRA adapter merged in (mergekit's PATH+LORA)
            adapters[str(i)] = resolve(_string(item["adapter"], f"{where}.adapter"))
            path = f"{path}+{adapters[str(i)]}"  # a runner that ignored `adapters` would fail, never drop it
        inputs.append(path)
    params = doc.get("parameters", {})
    if not isinstance(params, dict):
        raise ParameterError(f"{label}: [parameters] must be a table")
    options = {k: doc[k] for k in OPTION_KEYS if k in doc}
    if "output" in options:
        options["output"] = resolve(options["output"])
    base = resolve(doc["base"]) if isinstance(doc.get("base"), str) else None
    if "base_adapter" in doc:
        if base is None:
            raise ParameterError(f"{label}: base_adapter is a LoRA adapter merged into 'base'; give 'base' too")
        adapters["base"] = resolve(_string(doc["base_adapter"], f"{label}: base_adapter"))
        base = f"{base}+{adapters['base']}"
    return Recipe(doc["method"], base, inputs, dict(params), [float(w) for w in weights],
                  [str(n) for n in names] if all(names) else None, masks, options, "toml", adapters=adapters,
                  document=doc)


def _string(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise ParameterError(f"{where} must be the path of a PEFT LoRA adapter (folder or adapter_model file)")
    return value


def _resolver(folder: Path) -> Any:
    def resolve(value: str) -> str:
        path = Path(os.path.expanduser(value))
        return str(path if path.is_absolute() else folder / path)

    return resolve


