"""Merge recipes: our TOML format, and mergekit-style YAML for the methods both tools share.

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

mergekit YAML (paths relative to the current folder, as mergekit resolves them) for ``linear``,
``task_arithmetic``, ``ties``, ``dare_ties`` and ``dare_linear`` runs with mergekit's semantics: per-tensor
trim with an exact count (at least one entry kept), sign by the weighted sum with 0 -> +, division
by the summed weights of the agreeing models (``normalize``), DARE rescaled to the L1 norm
(``rescale``). Keys we do not support are errors, never silently ignored; ``int8_mask`` only
changes mergekit's memory use and is accepted.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from decimal import Decimal
from pathlib import Path
from typing import Any

from mergekit_dpt.errors import ParameterError, format_names
from mergekit_dpt.io.rawio import special_kind

TOML_KEYS = ("method", "base", "output", "dtype", "seed", "max_shard_size", "include", "exclude",
             "allow_missing", "allow_nonfinite", "task_vectors", "parameters", "inputs")
TOML_INPUT_KEYS = ("path", "name", "weight", "mask")
OPTION_KEYS = ("output", "dtype", "seed", "max_shard_size", "include", "exclude", "allow_missing", "allow_nonfinite",
               "task_vectors")
MERGEKIT_KEYS = ("merge_method", "base_model", "models", "parameters", "dtype", "out_dtype")
MERGEKIT_DTYPES = ("float32", "bfloat16", "float16", "float64")
# mergekit method -> the parameters it accepts (top level or per model)
MERGEKIT_METHODS: dict[str, tuple[str, ...]] = {
    "linear": ("weight", "normalize"),
    "task_arithmetic": ("weight", "normalize", "lambda", "int8_mask", "rescale"),
    "ties": ("weight", "density", "normalize", "lambda", "int8_mask", "rescale"),
    "dare_ties": ("weight", "density", "normalize", "lambda", "int8_mask", "rescale"),
    "dare_linear": ("weight", "density", "normalize", "lambda", "int8_mask", "rescale"),
}
PER_MODEL = ("weight", "density")


@dataclass(frozen=True)
class Recipe:
    """A parsed recipe: what ``dptmerge merge`` and :func:`mergekit_dpt.merge.merge` need."""

    method: str
    base: str | None
    inputs: list[str]
    params: dict[str, Any] = field(default_factory=dict)
    weights: list[float] | None = None
    names: list[str] | None = None
    masks: dict[str, str] = field(default_factory=dict)
    options: dict[str, Any] = field(default_factory=dict)
    source: str = "toml"  # "toml" | "mergekit"


MAX_RECIPE_BYTES = 1_000_000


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
        return parse_toml(text, recipe_path.parent, str(recipe_path))
    if suffix in (".yml", ".yaml"):
        return parse_mergekit_yaml(text, str(recipe_path))
    raise ParameterError(f"{recipe_path}: a recipe ends in .toml (our format) or .yml/.yaml (mergekit style)")


def _unknown(keys: Mapping[str, Any], allowed: tuple[str, ...], where: str) -> None:
    extra = sorted(k for k in keys if k not in allowed)
    if extra:
        raise ParameterError(f"{where}: unsupported key(s) {format_names(extra)}; supported: {', '.join(allowed)}")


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


def _load_yaml(text: str, label: str) -> Any:
    try:
        import yaml
    except ImportError:
        raise ParameterError("reading mergekit YAML recipes needs PyYAML: pip install 'mergekit-dpt[yaml]' "
                             "(or pip install pyyaml)") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ParameterError(f"{label} is not valid YAML: {exc}") from exc


def parse_mergekit_yaml(text: str, label: str = "<recipe>") -> Recipe:
    doc = _load_yaml(text, label)
    if not isinstance(doc, dict):
        raise ParameterError(f"{label}: a mergekit config is a mapping with merge_method, base_model, models")
    _unknown(doc, MERGEKIT_KEYS, label)
    method = doc.get("merge_method")
    if method not in MERGEKIT_METHODS:
        raise ParameterError(f"{label}: merge_method {method!r} is not supported in mergekit compatibility mode "
                             f"(supported: {', '.join(MERGEKIT_METHODS)}); write a TOML recipe for our methods")
    allowed = MERGEKIT_METHODS[method]
    shared = _params(doc.get("parameters") or {}, allowed, f"{label}: parameters")
    base = doc.get("base_model")
    if base is not None and not isinstance(base, str):
        raise ParameterError(f"{label}: base_model must be a path")
    models = _models(doc.get("models"), base, method, allowed, shared, label)
    options = {"dtype": _dtype(doc, label)} if _dtype(doc, label) else {}
    params, weights, inputs = _translate(method, models, shared, label)
    return Recipe(method if method != "dare_linear" else "dare_task_arithmetic",
                  None if method == "linear" else base, inputs, params, weights, None, {}, options, "mergekit")


def _params(raw: Any, allowed: tuple[str, ...], where: str) -> dict[str, Any]:
    if not isinstance(raw, dict):
        raise ParameterError(f"{where} must be a mapping")
    _unknown(raw, allowed, where)
    for key, value in raw.items():
        if isinstance(value, (list, dict)):
            raise ParameterError(f"{where}.{key}: per-layer gradients and filtered values are not supported; "
                                 "give one number")
        if not isinstance(value, (int, float, bool)):
            raise ParameterError(f"{where}.{key} must be a number or true/false, got {value!r}")
    return dict(raw)


def _models(raw: Any, base: str | None, method: str, allowed: tuple[str, ...], shared: dict[str, Any],
            label: str) -> list[tuple[str, dict[str, Any]]]:
    if not isinstance(raw, list) or not raw:
        raise ParameterError(f"{label}: 'models' must list the models to merge")
    models = []
    for i, entry in enumerate(raw):
        where = f"{label}: models[{i}]"
        if not isinstance(entry, dict) or not isinstance(entry.get("model"), str):
            raise ParameterError(f"{where} needs 'model: PATH' (a local path; hub names are not fetched)")
        _unknown(entry, ("model", "parameters"), where)
        if method != "linear" and entry["model"] == base:
            continue  # mergekit lists the base among the models; it is not a task
        per_model = _params(entry.get("parameters") or {}, PER_MODEL, f"{where}.parameters")
        models.append((entry["model"], {**{k: shared[k] for k in PER_MODEL if k in shared}, **per_model}))
    if not models:
        raise ParameterError(f"{label}: no model to merge besides the base")
    if method != "linear" and base is None:
        raise ParameterError(f"{label}: merge_method {method} needs base_model")
    return models


def _dtype(doc: Mapping[str, Any], label: str) -> str | None:
    value = doc.get("out_dtype", doc.get("dtype"))
    if value is None:
        return None
    if value not in MERGEKIT_DTYPES:
        raise ParameterError(f"{label}: dtype {value!r} is not supported (supported: {', '.join(MERGEKIT_DTYPES)})")
    return str(value)


def _percent(density: Any, where: str) -> float:
    exact = Decimal(str(density))
    if not exact > 0:
        raise ParameterError(f"{where}: density must be > 0, got {density}")
    return float(min(exact, Decimal(1)) * 100)


def _translate(method: str, models: list[tuple[str, dict[str, Any]]], shared: dict[str, Any],
               label: str) -> tuple[dict[str, Any], list[float], list[str]]:
    inputs = [path for path, _ in models]
    weights = []
    for path, p in models:
        if "weight" not in p:
            raise ParameterError(f"{label}: model {path!r} has no weight (mergekit requires one)")
        weights.append(float(p["weight"]))
    normalize = shared.get("normalize", method in ("linear", "ties"))
    if method == "linear":
        return {"normalize": normalize}, weights, inputs
    params: dict[str, Any] = {"lambda": float(shared.get("lambda", 1.0))}
    rescale = shared.get("rescale", method.startswith("dare"))
    densities = [p.get("density", 1.0) for _, p in models]
    if method == "task_arithmetic":
        if rescale:
            raise ParameterError(f"{label}: rescale applies only to sparsified merges")
        return {**params, "normalize": normalize}, weights, inputs
    if method == "ties":
        if rescale:
            raise ParameterError(f"{label}: ties with rescale: true (L1 rescale of the trim) is not supported")
        return {**params, "k": [_percent(d, label) for d in densities], "scope": "tensor", "rule": "exact_count",
                "min_keep": 1, "zero_sign": "positive", "disjoint": "mean" if normalize else "sum"}, weights, inputs
    drop = [float(1 - min(Decimal(str(d)), Decimal(1))) for d in densities]
    params |= {"p": drop, "rescale": "l1" if rescale else "none"}
    if method == "dare_linear":
        return {**params, "normalize": normalize}, weights, inputs
    return {**params, "trim": False, "scope": "tensor", "zero_sign": "positive",
            "disjoint": "mean" if normalize else "sum"}, weights, inputs
