"""Merge recipes: our TOML format, and mergekit YAML configs run with mergekit's semantics.

TOML (paths relative to the recipe's folder)::

    method = "ties"
    base = "base.safetensors"
    output = "merged.safetensors"        # optional; -o overrides
    dtype = "bfloat16"                    # optional: same | float32 | bfloat16 | float16
    seed = 0                              # optional; also max_shard_size, include, exclude,
                                          # allow_missing, task_vectors
    [parameters]
    k = 20
    lambda = 1.0
    [[inputs]]
    path = "plan.safetensors"
    name = "plan"                         # optional
    weight = 1.0                          # optional
    mask = "plan_mask.safetensors"        # optional DPT mask
    adapter = "lora/"                     # optional: a PEFT LoRA adapter merged into path (mergekit's
                                          # PATH+LORA); base_adapter = "..." does the same for the base

mergekit YAML (paths relative to the current folder, as mergekit resolves them): ``linear``,
``task_arithmetic``, ``ties``, ``dare_ties``, ``dare_linear``, ``slerp``, ``nuslerp``, ``multislerp``,
``model_stock`` and ``passthrough``, with
``models:`` or ``slices:`` (``layer_range``), gradients (lists spread over the layers) and filters
(``{filter, value}`` lists) evaluated per tensor as mergekit does, ``dtype``/``out_dtype``,
``model: PATH+LORA`` (a PEFT LoRA adapter merged into PATH, :mod:`.models`),
``tokenizer_source`` (``base`` or a model), ``chat_template`` (the template text). TIES and DARE run
with mergekit's per-tensor rules (exact-count trim keeping at least one entry, sign by the weighted
sum with 0 -> +, division by the summed weights of the agreeing models). Keys we do not support are
errors, never silently ignored; ``int8_mask`` only changes mergekit's memory use and is accepted.

:func:`write_recipe` runs any recipe (a mergekit config with slices or per-tensor values needs it);
:func:`explain` says what each tensor group resolves to without reading tensor data.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from pathlib import Path

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.io.rawio import special_kind
from mergekit_dpt.merge.recipes.common import Recipe
from mergekit_dpt.merge.recipes.mergekit_config import MERGEKIT_DTYPES, MERGEKIT_KEYS, RULES, parse_mergekit_yaml
from mergekit_dpt.merge.recipes.run import explain, merge_recipe, write_recipe
from mergekit_dpt.merge.recipes.toml_recipe import OPTION_KEYS, TOML_INPUT_KEYS, TOML_KEYS, parse_toml

MAX_RECIPE_BYTES = 1_000_000
MERGEKIT_METHODS = tuple(RULES)


def load_recipe(path: str | os.PathLike[str]) -> Recipe:
    """A recipe from a ``.toml`` or ``.yml``/``.yaml`` file (ParameterError on any problem)."""
    recipe_path = Path(os.fspath(path))
    try:
        info = recipe_path.stat()
        kind = special_kind(info.st_mode)  # a FIFO or a device would block or never end
        if kind is not None:
            raise ParameterError(f"the recipe {recipe_path} is {kind}, not a regular file; give a .toml or .yml file")
        if info.st_size > MAX_RECIPE_BYTES:
            raise ParameterError(f"the recipe {recipe_path} has {info.st_size:,} bytes; a recipe is a small text "
                                 f"file (at most {MAX_RECIPE_BYTES:,} bytes)")
        text = recipe_path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ParameterError(f"cannot read the recipe {recipe_path}: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ParameterError(f"the recipe {recipe_path} is not UTF-8 text (byte {exc.start}); "
                             "save it as UTF-8") from exc
    suffix = recipe_path.suffix.lower()
    if suffix == ".toml":
        recipe = parse_toml(text, recipe_path.parent, str(recipe_path))
    elif suffix in (".yml", ".yaml"):
        recipe = parse_mergekit_yaml(text, str(recipe_path))
    else:
        raise ParameterError(f"{recipe_path}: a recipe ends in .toml (our format) or .yml/.yaml (mergekit style)")
    return dataclasses.replace(recipe, text_sha256=hashlib.sha256(text.encode("utf-8")).hexdigest())


__all__ = [
    "MAX_RECIPE_BYTES", "MERGEKIT_DTYPES", "MERGEKIT_KEYS", "MERGEKIT_METHODS", "OPTION_KEYS", "TOML_INPUT_KEYS",
    "TOML_KEYS", "Recipe", "explain", "load_recipe", "merge_recipe", "parse_mergekit_yaml", "parse_toml",
    "write_recipe",
]
