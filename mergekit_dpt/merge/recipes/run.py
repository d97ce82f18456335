"""Running a mergekit config through the engine, and ``explain`` (what each tensor resolves to).

A config without slices, gradients or filters runs exactly as a plain ``merge`` call. Otherwise the
models are opened (headers only), the output tensors planned (:mod:`.layout`), every model seen
through a :class:`~.layout.RenamedStore` under the output names, and the engine given a per-tensor
resolver (``tensor_params``) that evaluates gradients and filters for each tensor.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge.api import MergeResult
from mergekit_dpt.merge.recipes.common import Recipe
from mergekit_dpt.merge.recipes.layout import Layout, Planned, RenamedStore, normalized_slices, num_layers, plan_tensors
from mergekit_dpt.merge.recipes.mergekit_config import MergekitConfig, Slice, translate
from mergekit_dpt.merge.recipes.models import model_path, open_model
from mergekit_dpt.merge.recipes.result import RecipeResult


def open_layout(config: MergekitConfig) -> Layout:
    """Open every model the config names and plan its output tensors (ParameterError on a mismatch)."""
    stores: dict[str, Any] = {}
    try:
        for model in config.models():
            stores[model] = _open(model, config.label)
        counts = {m: num_layers(s, model_path(m)) for m, s in stores.items()}
        slices = normalized_slices(config, counts)
        names = {m: s.keys() for m, s in stores.items()}
        planned = plan_tensors(slices, names, config.label)
        tasks = _tasks(config, slices)
        vocabulary = None
        if config.tokenizer_source is not None:
            from mergekit_dpt.merge.recipes.vocab import build_vocabulary

            vocabulary = build_vocabulary(config, config.label)
    except BaseException:
        for store in stores.values():
            store.close()
        raise
    return Layout(config, stores, slices, planned, tasks, vocabulary)


def _open(model: str, label: str) -> Any:
    """One model of a config; a MODEL+LORA whose parts do not open is an error naming the reference."""
    from mergekit_dpt.errors import CheckpointError

    try:
        return open_model(model)
    except CheckpointError as exc:
        if "+" not in model:
            raise
        raise CheckpointError(f"{label}: model {model!r} (MODEL+LORA_ADAPTER): {exc}") from exc


def _tasks(config: MergekitConfig, slices: list[Slice]) -> list[str]:
    if config.method == "passthrough":
        for i, s in enumerate(slices):
            if len(s.sources) != 1:
                raise ParameterError(f"{config.label}: slices[{i}]: passthrough takes exactly one source per slice")
        return []
    for i, s in enumerate(slices):
        if s.base is not None and s.base != config.base:
            raise ParameterError(f"{config.label}: slices[{i}].base_model differs from base_model; a base per "
                                 f"slice is not supported")
    models = [src.model for src in slices[0].sources]
    for i, s in enumerate(slices[1:], 1):
        if sorted(src.model for src in s.sources) != sorted(models):
            raise ParameterError(f"{config.label}: slices[{i}] merges other models than slices[0]; only passthrough "
                                 f"takes different models per slice")
    if len(set(models)) != len(models):
        raise ParameterError(f"{config.label}: a model is listed twice in one slice")
    return [m for m in models if not config.base_is_task or m != config.base]


def resolver(layout: Layout, spec: Any) -> Callable[[str], tuple[Any, tuple[float, ...]]]:
    """tensor name -> (parsed parameters, weights), evaluated once per tensor."""
    from mergekit_dpt.merge.params import parse_params

    planned = layout.by_name()
    parsed: dict[str, tuple[Any, tuple[float, ...]]] = {}
    cache: dict[str, tuple[Any, tuple[float, ...]]] = {}

    def resolve(key: str) -> tuple[Any, tuple[float, ...]]:
        if key not in cache:
            merge, per_model = layout.mergekit_values(planned[key])
            raw, weights = translate(layout.config, merge, per_model, key)
            sig = repr((sorted(raw.items()), weights))
            if sig not in parsed:
                params = parse_params(spec.params, raw, len(weights), spec.name)
                spec.needs(params, tuple(weights))
                parsed[sig] = (params, tuple(weights))
            cache[key] = parsed[sig]
        return cache[key]

    return resolve


def _views(layout: Layout) -> tuple[RenamedStore, list[RenamedStore]]:
    source = _sources(layout)
    if layout.config.method == "passthrough":
        composed = RenamedStore({p.name: source(p.sources[0][0], p) for p in layout.planned}, "<passthrough>")
        return composed, [composed]
    views = {m: RenamedStore({p.name: source(m, p) for p in layout.planned}, m) for m in layout.stores}
    if not layout.config.base_is_task:  # the first model is the reference point and an input
        first = layout.tasks[0]
        return views[first], [views[m] for m in layout.tasks]
    return views[layout.config.base or ""], [views[m] for m in layout.tasks]


def _sources(layout: Layout) -> Callable[[str, Planned], tuple[Any, str]]:
    """(store, name) serving output tensor ``p`` of model ``m``: the checkpoint itself, or, for the
    vocabulary tensors under ``tokenizer_source``, the rows re-indexed to the output tokenizer."""
    stores, vocab = layout.stores, layout.vocabulary
    if vocab is None:
        return lambda m, p: (stores[m], dict(p.sources)[m])
    from mergekit_dpt.merge.recipes.vocab import PermutedTensors, is_vocab_tensor

    planned = layout.by_name()
    permuted = {m: PermutedTensors(m, vocab, planned, stores) for m in stores}
    return lambda m, p: (permuted[m], p.name) if is_vocab_tensor(p.name) else (stores[m], dict(p.sources)[m])


def merge_recipe(recipe: Recipe, *, dtype: str | None = None, seed: int = 0, **options: Any) -> MergeResult:
    """A lazy :class:`~mergekit_dpt.merge.MergeResult` of a recipe (``options`` as for ``merge``)."""
    from mergekit_dpt.merge.api import build_plan
    from mergekit_dpt.merge.params import params_to_json
    from mergekit_dpt.merge.registry import get_method

    out_dtype = dtype or recipe.options.get("dtype", "same")
    config: MergekitConfig | None = recipe.config
    if config is None or config.uniform():
        base, inputs = adapted_models(recipe)
        plan = build_plan(recipe.method, base, inputs, weights=recipe.weights, dtype=out_dtype,
                          seed=seed, params=recipe.params, **options)
        return RecipeResult(plan, recipe, None)
    layout = open_layout(config)
    try:
        spec = get_method(recipe.method)
        resolve = resolver(layout, spec)
        first, weights = resolve(layout.planned[0].name)
        base, inputs = _views(layout)
        plan = build_plan(spec, base, inputs, weights=list(weights), dtype=out_dtype, seed=seed,  # type: ignore[arg-type]
                          params=params_to_json(first), tensor_params=resolve, **options)
    except BaseException:
        layout.close()
        raise
    return RecipeResult(plan, recipe, layout, resolve)


def adapted_models(recipe: Recipe) -> tuple[Any, list[Any]]:
    """A TOML recipe's base and inputs, ``adapter =`` entries as ``BASE+ADAPTER`` models: opened by the
    merge's own input reading (so an adapter on the merge base is its exact delta, as on the command line)."""
    from mergekit_dpt.taskvector.adapted import AdaptedModel

    def model(item: Any, slot: str) -> Any:
        if slot not in recipe.adapters or item is None:
            return item
        adapter = recipe.adapters[slot]
        return AdaptedModel(str(item).removesuffix(f"+{adapter}"), adapter)  # the TOML reader wrote PATH+ADAPTER

    return model(recipe.base, "base"), [model(item, str(i)) for i, item in enumerate(recipe.inputs)]


def write_recipe(recipe: Recipe, output: str | os.PathLike[str], *, max_shard_size: int | str | None = None,
                 progress: Any = None, overwrite: bool = False, **options: Any) -> Any:
    """Run a recipe into ``output`` (a folder gets the base's config.json, layer count updated, and tokenizer)."""
    with merge_recipe(recipe, **options) as result:
        return result.save(output, max_shard_size=max_shard_size, progress=progress, overwrite=overwrite)


def _fmt(value: Any) -> str:
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def _describe_values(merge: Mapping[str, Any], per_model: list[tuple[str, dict[str, Any]]]) -> str:
    parts = [f"{k}={_fmt(v)}" for k, v in merge.items() if v is not None]
    for model, values in per_model:
        shown = ", ".join(f"{k}={_fmt(v)}" for k, v in values.items() if v is not None)
        if shown:
            parts.append(f"{Path(model).name or model}: {shown}")
    return "; ".join(parts)


def explain_layout(layout: Layout, method: str) -> str:
    """Per group of output tensors: the models (and layers) they come from and the resolved parameters."""
    config = layout.config
    lines = [f"{config.label}: merge_method {config.method} (runs as {method}), base_model {config.base or '-'}, "
             f"{len(layout.planned)} output tensors, "
             f"{1 + max((p.layer for p in layout.planned if p.layer is not None), default=-1)} layers"]
    if layout.vocabulary is not None:
        lines.append(f"  tokenizer_source {config.tokenizer_source}: {layout.vocabulary.size} tokens; embedding and "
                     f"LM-head rows re-indexed by token (a token a model lacks: mergekit's fallback rows)")
    groups: dict[tuple[str, str], list[str]] = {}
    for p in layout.planned:
        merge, per_model = layout.mergekit_values(p)
        if p.layer is None:
            key = f"{p.name} <- {', '.join(Path(m).name or m for m, _ in p.sources)}"
        else:
            origin = ", ".join(f"{Path(m).name or m} layer {_input_layer(n)}" for m, n in p.sources)
            key = f"layer {p.layer} <- {origin}"
        groups.setdefault((key, _describe_values(merge, per_model)), []).append(p.name)
    per_layer: dict[int | None, int] = {}
    by_name = layout.by_name()
    for p in layout.planned:
        per_layer[p.layer] = per_layer.get(p.layer, 0) + 1
    for (key, values), names in groups.items():
        layer = by_name[names[0]].layer
        if not key.startswith("layer"):
            shown = ""
        elif len(names) == per_layer[layer] and len(names) > 1:
            shown = f": all {len(names)} tensors"
        else:
            shown = f": {_suffixes(names)}"
        lines.append(f"  {key}{shown}\n      {values or '(no parameters)'}")
    return "\n".join(lines)


def _input_layer(name: str) -> str:
    from mergekit_dpt.merge.recipes.layout import split_layer

    part = split_layer(name)
    return str(part[1]) if part else "?"


def _suffixes(names: list[str]) -> str:
    from mergekit_dpt.merge.recipes.layout import split_layer

    rests = [(split_layer(n) or ("", 0, n))[2] for n in names]
    return ", ".join(rests)


def explain(recipe_path: str | os.PathLike[str]) -> str:
    """What a mergekit recipe resolves to, tensor group by tensor group (reads headers, no tensor data)."""
    from mergekit_dpt.merge.recipes import load_recipe

    recipe = load_recipe(recipe_path)
    if recipe.config is None:
        return (f"{recipe_path}: method {recipe.method}, base {recipe.base or '-'}, inputs "
                f"{', '.join(recipe.inputs)}, parameters {recipe.params}, weights {recipe.weights}")
    layout = open_layout(recipe.config)
    try:
        return explain_layout(layout, recipe.method)
    finally:
        layout.close()
