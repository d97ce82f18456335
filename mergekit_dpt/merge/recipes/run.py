"""Running a mergekit config through the engine, and ``explain`` (what each tensor resolves to).

A config without slices, gradients or filters runs exactly as a plain ``merge`` call. Otherwise the
models are opened (headers only), the output tensors planned (:mod:`.layout`), every model seen
through a :class:`~.layout.RenamedStore` under the output names, and the engine given a per-tensor
resolver (``tensor_params``) that evaluates gradients and filters for each tensor.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge.api import MergeResult
from mergekit_dpt.merge.recipes.common import Recipe
from mergekit_dpt.merge.recipes.layout import Planned, RenamedStore, normalized_slices, num_layers, plan_tensors
from mergekit_dpt.merge.recipes.mergekit_config import MergekitConfig, Slice, translate

TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "tokenizer.model", "special_tokens_map.json",
                   "vocab.json", "merges.txt", "added_tokens.json")


@dataclass
class Layout:
    """A config's output tensors, with the opened model checkpoints (headers only until read)."""

    config: MergekitConfig
    stores: dict[str, Any]
    slices: list[Slice]
    planned: list[Planned]
    tasks: list[str]  # the models that are inputs (besides the base), in order

    def close(self) -> None:
        for store in self.stores.values():
            store.close()

    def by_name(self) -> dict[str, Planned]:
        return {p.name: p for p in self.planned}

    def mergekit_values(self, p: Planned) -> tuple[dict[str, Any], list[tuple[str, dict[str, Any]]]]:
        """mergekit's evaluated parameters of one output tensor: the merge's, and each input model's."""
        config, slice_ = self.config, self.slices[p.slice]
        names = dict(p.sources)
        merge = {n: config.value(n, None, p.name, p.t, slice_) for n in config.rule.merge}
        models = [p.sources[0][0]] if config.method == "passthrough" else self.tasks
        per_model = [(m, {n: config.value(n, m, names[m], p.t, slice_) for n in config.rule.per_model})
                     for m in models]
        return merge, per_model


def open_layout(config: MergekitConfig) -> Layout:
    """Open every model the config names and plan its output tensors (ParameterError on a mismatch)."""
    from mergekit_dpt.io import open_checkpoint

    stores: dict[str, Any] = {}
    try:
        for model in config.models():
            stores[model] = open_checkpoint(model)
        counts = {m: num_layers(s, m) for m, s in stores.items()}
        slices = normalized_slices(config, counts)
        names = {m: s.keys() for m, s in stores.items()}
        planned = plan_tensors(slices, names, config.label)
        tasks = _tasks(config, slices)
    except BaseException:
        for store in stores.values():
            store.close()
        raise
    return Layout(config, stores, slices, planned, tasks)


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
    stores = layout.stores
    if layout.config.method == "passthrough":
        composed = RenamedStore({p.name: (stores[p.sources[0][0]], p.sources[0][1]) for p in layout.planned},
                                "<passthrough>")
        return composed, [composed]
    views = {m: RenamedStore({p.name: (stores[m], dict(p.sources)[m]) for p in layout.planned}, m)
             for m in layout.stores}
    if not layout.config.base_is_task:  # the first model is the reference point and an input
        first = layout.tasks[0]
        return views[first], [views[m] for m in layout.tasks]
    return views[layout.config.base or ""], [views[m] for m in layout.tasks]


def merge_recipe(recipe: Recipe, *, dtype: str | None = None, seed: int = 0, **options: Any) -> MergeResult:
    """A lazy :class:`~mergekit_dpt.merge.MergeResult` of a recipe (``options`` as for ``merge``)."""
    from mergekit_dpt.merge.api import build_plan
    from mergekit_dpt.merge.params import params_to_json
    from mergekit_dpt.merge.registry import get_method

    out_dtype = dtype or recipe.options.get("dtype", "same")
    config: MergekitConfig | None = recipe.config
    if config is None or config.uniform():
        plan = build_plan(recipe.method, recipe.base, recipe.inputs, weights=recipe.weights, dtype=out_dtype,
                          seed=seed, params=recipe.params, **options)
        return plan_result(plan, config, None)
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
    return RecipeResult(plan, config, layout)


def plan_result(plan: Any, config: MergekitConfig | None, layout: Layout | None) -> MergeResult:
    return MergeResult(plan) if config is None else RecipeResult(plan, config, layout)


class RecipeResult(MergeResult):
    """A mergekit config's result: closes the checkpoints behind its views, writes mergekit's side files."""

    def __init__(self, plan: Any, config: MergekitConfig, layout: Layout | None) -> None:
        super().__init__(plan)
        self.config = config
        self.layout = layout

    def close(self) -> None:
        super().close()
        if self.layout is not None:
            self.layout.close()

    def _side_files(self, folder: bool) -> tuple[list[Path], dict[str, bytes]]:
        if not folder:
            return [], {}
        if self.layout is None and not (self.config.tokenizer_source or self.config.chat_template):
            return super()._side_files(folder)
        return side_files_of(self.config, self.layout, self.plan.dtype)


def write_recipe(recipe: Recipe, output: str | os.PathLike[str], *, max_shard_size: int | str | None = None,
                 progress: Any = None, overwrite: bool = False, **options: Any) -> Any:
    """Run a recipe into ``output`` (a folder gets the base's config.json, layer count updated, and tokenizer)."""
    with merge_recipe(recipe, **options) as result:
        return result.save(output, max_shard_size=max_shard_size, progress=progress, overwrite=overwrite)


def side_files_of(config: MergekitConfig, layout: Layout | None, dtype: str) -> tuple[list[Path], dict[str, bytes]]:
    """What mergekit writes beside the tensors: the base's (or first model's) files, config.json with the
    output's layer count and dtype, the tokenizer of ``tokenizer_source``, ``chat_template`` set."""
    from mergekit_dpt.io import side_files
    from mergekit_dpt.io.sidefiles import json_bytes, with_dtype

    first = Path(config.base or config.models()[0])
    tok = first if config.tokenizer_source in (None, "base") else Path(str(config.tokenizer_source))
    copy = [p for p in (side_files(first) if first.is_dir() else []) if p.name not in TOKENIZER_FILES]
    copy += [tok / n for n in TOKENIZER_FILES if (tok / n).is_file()]
    extra: dict[str, bytes] = {}
    source = first / "config.json"
    if source.is_file():
        doc = json.loads(source.read_text(encoding="utf-8"))
        if layout is not None:
            layers = 1 + max((p.layer for p in layout.planned if p.layer is not None), default=-1)
            doc.update({k: layers for k in ("num_hidden_layers", "n_layer") if k in doc})
        extra["config.json"] = json_bytes(doc if dtype == "same" else with_dtype(doc, dtype))
    template = tok / "tokenizer_config.json"
    if config.chat_template and template.is_file():
        doc = json.loads(template.read_text(encoding="utf-8"))
        doc["chat_template"] = config.chat_template
        extra["tokenizer_config.json"] = json_bytes(doc)
    return [p for p in copy if p.name not in extra], extra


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
