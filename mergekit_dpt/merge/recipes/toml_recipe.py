"""Our TOML recipe format (paths relative to the recipe's folder); see :mod:`mergekit_dpt.merge.recipes`."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge.recipes.common import Recipe
from mergekit_dpt.merge.recipes.common import unknown_keys as _unknown

TOML_KEYS = ("method", "base", "output", "dtype", "seed", "max_shard_size", "include", "exclude",
             "allow_missing", "allow_nonfinite", "task_vectors", "parameters", "inputs")
TOML_INPUT_KEYS = ("path", "name", "weight", "mask")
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
    inputs, names, weights, masks = [], [], [], {}
    for i, item in enumerate(items):
        where = f"{label}: inputs[{i}]"
        if not isinstance(item, dict) or not isinstance(item.get("path"), str):
            raise ParameterError(f"{where} needs a 'path'")
        _unknown(item, TOML_INPUT_KEYS, where)
        inputs.append(resolve(item["path"]))
        names.append(item.get("name"))
        weights.append(item.get("weight", 1.0))
        if "mask" in item:
            masks[str(i + 1)] = resolve(item["mask"])
    params = doc.get("parameters", {})
    if not isinstance(params, dict):
        raise ParameterError(f"{label}: [parameters] must be a table")
    options = {k: doc[k] for k in OPTION_KEYS if k in doc}
    if "output" in options:
        options["output"] = resolve(options["output"])
    base = resolve(doc["base"]) if isinstance(doc.get("base"), str) else None
    return Recipe(doc["method"], base, inputs, dict(params), [float(w) for w in weights],
                  [str(n) for n in names] if all(names) else None, masks, options, "toml")


def _resolver(folder: Path) -> Any:
    def resolve(value: str) -> str:
        path = Path(os.path.expanduser(value))
        return str(path if path.is_absolute() else folder / path)

    return resolve


