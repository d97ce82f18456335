"""mergekit YAML configs: parsing, checking, and the per-method parameter rules.

Paths are relative to the current folder, as mergekit resolves them; hub names are not fetched.
Every key we do not support is an error naming the key and the file (mergekit ignores unknown
keys, so ``desnity:`` would silently run unpruned there). See :mod:`.settings` for gradients and
filters, :mod:`.layout` for slices, and :mod:`.run` for running a config through the engine.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from decimal import Decimal
from typing import Any

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge.recipes.common import Recipe, load_yaml, unknown_keys
from mergekit_dpt.merge.recipes.models import split_reference
from mergekit_dpt.merge.recipes.settings import check_setting, evaluate, varies

MERGEKIT_KEYS = ("merge_method", "base_model", "models", "slices", "parameters", "dtype", "out_dtype",
                 "tokenizer_source", "chat_template")
MERGEKIT_DTYPES = ("float32", "bfloat16", "float16", "float64")
REQUIRED = "<required>"
_GTA = {"int8_mask": False, "lambda": 1.0}  # int8_mask only changes mergekit's memory use


@dataclass(frozen=True)
class Rule:
    """A mergekit method: its parameters for the whole merge and per model, with mergekit's defaults."""

    ours: str  # our method name
    merge: dict[str, Any]  # parameters of the whole merge (mergekit's ``parameters()``)
    per_model: dict[str, Any]  # per-model parameters (mergekit's ``tensor_parameters()``)
    base: str = "task"  # "task": the base is theta_0, not a task; "none": every model is an input; "optional"


def _gta(normalize: bool, rescale: bool, **extra: Any) -> Rule:
    return Rule("", {**_GTA, "normalize": normalize, "rescale": rescale}, {"weight": REQUIRED, "density": 1.0, **extra})


RULES: dict[str, Rule] = {
    "linear": Rule("linear", {"normalize": True}, {"weight": REQUIRED}, "none"),
    "task_arithmetic": _gta(False, False),
    "ties": _gta(True, False),
    "dare_ties": _gta(False, True),
    "dare_linear": _gta(False, True),
    "breadcrumbs": _gta(False, False, gamma=0.01),
    "breadcrumbs_ties": _gta(False, False, gamma=0.01),
    "della": _gta(True, True, epsilon=0.15),
    "della_linear": _gta(False, True, epsilon=0.15),
    "slerp": Rule("slerp", {"t": REQUIRED}, {}),
    "nuslerp": Rule("nuslerp", {"nuslerp_row_wise": False, "nuslerp_flatten": True}, {"weight": REQUIRED}, "optional"),
    "multislerp": Rule("multislerp", {"normalize_weights": True, "eps": 1e-8}, {"weight": REQUIRED}, "optional"),
    "model_stock": Rule("model_stock", {"filter_wise": False}, {}),
    "passthrough": Rule("passthrough", {}, {"scale": None}, "none"),
}
OURS = {"task_arithmetic": "task_arithmetic", "ties": "ties", "dare_ties": "dare_ties",
        "dare_linear": "dare_task_arithmetic", "breadcrumbs": "breadcrumbs", "breadcrumbs_ties": "breadcrumbs",
        "della": "della", "della_linear": "della"}


@dataclass(frozen=True)
class Source:
    """One input of a slice: a model and (for ``slices``) its layer range."""

    model: str
    layer_range: tuple[int, int] | None  # None: every layer (the ``models:`` shorthand)
    params: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Slice:
    sources: list[Source]
    params: dict[str, Any] = field(default_factory=dict)
    base: str | None = None


@dataclass(frozen=True)
class MergekitConfig:
    """A checked mergekit config (models as given; the base is added to ``models:`` at layout time)."""

    label: str
    method: str
    base: str | None
    slices: list[Slice]
    shorthand: bool  # True: written with ``models:`` (one slice over every layer)
    params: dict[str, Any]
    dtype: str | None = None
    out_dtype: str | None = None
    tokenizer_source: str | None = None
    chat_template: str | None = None

    @property
    def rule(self) -> Rule:
        return RULES[self.method]

    @property
    def base_is_task(self) -> bool:
        """True when the base is theta_0 and not one of the merged models."""
        return self.rule.base == "task" or (self.rule.base == "optional" and self.base is not None)

    def models(self) -> list[str]:
        """Every model the config names, in order of first mention (the base first)."""
        seen = [self.base] if self.base else []
        for s in self.slices:
            seen += [src.model for src in s.sources]
        return list(dict.fromkeys(seen))

    def adapters(self) -> list[str]:
        """The ``MODEL+LORA`` references (a LoRA adapter merged into a model), in order."""
        return [m for m in self.models() if "+" in m]

    def uniform(self) -> bool:
        """True when no parameter varies by tensor (no gradient, no filter), there are no slices and no
        ``MODEL+LORA`` reference and no ``tokenizer_source`` (vocabulary rows re-indexed by token): such a
        config runs as a plain merge of the paths it names."""
        if self.adapters() or self.tokenizer_source is not None:
            return False
        every = [self.params] + [s.params for s in self.slices] + [src.params for s in self.slices for src in s.sources]
        return self.shorthand and not any(varies(v) for p in every for v in p.values())

    def value(self, name: str, model: str | None, tensor: str, t: float, slice_: Slice) -> Any:
        """mergekit's lookup: the model's own setting in the slice, the slice's, the top level's, the default."""
        levels = [src.params for src in slice_.sources if src.model == model] if model is not None else []
        for params in [*levels, slice_.params, self.params]:
            if name in params:
                found = evaluate(params[name], tensor, t)
                if found is not None:
                    return found
        default = (self.rule.per_model if model is not None else self.rule.merge).get(name)
        return None if default == REQUIRED else default  # a missing required value: translate() says so


def parse_mergekit_yaml(text: str, label: str = "<recipe>") -> Recipe:
    """A Recipe from mergekit YAML; ``recipe.config`` holds the checked config (no file is opened)."""
    doc = load_yaml(text, label)
    if not isinstance(doc, dict):
        raise ParameterError(f"{label}: a mergekit config is a mapping with merge_method, base_model, models")
    unknown_keys(doc, MERGEKIT_KEYS, label)
    method = doc.get("merge_method")
    if method not in RULES:
        raise ParameterError(f"{label}: merge_method {method!r} is not supported in mergekit compatibility mode "
                             f"(supported: {', '.join(RULES)}); write a TOML recipe for our methods")
    config = _config(doc, method, label)
    return dataclasses.replace(_recipe(config), document=doc)


def _config(doc: Mapping[str, Any], method: str, label: str) -> MergekitConfig:
    rule = RULES[method]
    base = _path(doc.get("base_model"), f"{label}: base_model")
    params = _params(doc.get("parameters"), rule, None, f"{label}: parameters")
    if ("models" in doc) == ("slices" in doc):
        raise ParameterError(f"{label}: give exactly one of 'models' and 'slices'")
    shorthand = "models" in doc
    slices = [_shorthand(doc["models"], rule, label)] if shorthand else _slices(doc["slices"], rule, label)
    if rule.base == "task" and base is None:
        raise ParameterError(f"{label}: merge_method {method} needs base_model")
    tokenizer = doc.get("tokenizer_source")
    if tokenizer == "union":
        raise ParameterError(f"{label}: tokenizer_source: union (a merged vocabulary) is not supported; use "
                             f"'base' or the path of one of the models")
    if tokenizer is not None and not isinstance(tokenizer, str):
        raise ParameterError(f"{label}: tokenizer_source must be 'base' or a model path")
    template = doc.get("chat_template")
    if template is not None and (not isinstance(template, str) or len(template) < 20 or "{" not in template):
        raise ParameterError(f"{label}: chat_template must be the Jinja template text; template names such as "
                             f"'chatml' or 'auto' are not supported")
    return MergekitConfig(label, method, base, slices, shorthand, params, _dtype(doc, "dtype", label),
                          _dtype(doc, "out_dtype", label), tokenizer, template)


def _path(value: Any, where: str) -> str | None:
    if value is None:
        return None
    if not isinstance(value, str):
        raise ParameterError(f"{where} must be a path")
    split_reference(value, where)  # MODEL or MODEL+LORA (the adapter merged into MODEL, as mergekit does)
    return value


def _params(raw: Any, rule: Rule, model: str | None, where: str) -> dict[str, Any]:
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise ParameterError(f"{where} must be a mapping")
    allowed = tuple(rule.per_model) if model is not None else (*rule.merge, *rule.per_model)
    for key in raw:
        if model is not None and key in rule.merge:
            raise ParameterError(f"{where}.{key}: {key!r} is a parameter of the whole merge (mergekit ignores it "
                                 f"per model); give it under the top-level or the slice's parameters")
    unknown_keys(raw, allowed, where)
    for key, value in raw.items():
        check_setting(value, f"{where}.{key}")
    return dict(raw)


def _shorthand(raw: Any, rule: Rule, label: str) -> Slice:
    if not isinstance(raw, list) or not raw:
        raise ParameterError(f"{label}: 'models' must list the models to merge")
    sources = []
    for i, entry in enumerate(raw):
        where = f"{label}: models[{i}]"
        if not isinstance(entry, dict) or not isinstance(entry.get("model"), str):
            raise ParameterError(f"{where} needs 'model: PATH' (a local path; hub names are not fetched)")
        unknown_keys(entry, ("model", "parameters"), where)
        model = _path(entry["model"], f"{where}.model") or ""
        sources.append(Source(model, None, _params(entry.get("parameters"), rule, model, f"{where}.parameters")))
    return Slice(sources)


def _slices(raw: Any, rule: Rule, label: str) -> list[Slice]:
    if not isinstance(raw, list) or not raw:
        raise ParameterError(f"{label}: 'slices' must list the output slices")
    out = []
    for i, entry in enumerate(raw):
        where = f"{label}: slices[{i}]"
        if not isinstance(entry, dict) or not isinstance(entry.get("sources"), list) or not entry["sources"]:
            raise ParameterError(f"{where} needs 'sources: [{{model, layer_range}}, ...]'")
        unknown_keys(entry, ("sources", "parameters", "base_model"), where)
        sources = [_source(src, rule, f"{where}.sources[{j}]") for j, src in enumerate(entry["sources"])]
        lengths = {s.layer_range[1] - s.layer_range[0] for s in sources if s.layer_range is not None}
        if len(lengths) != 1:
            raise ParameterError(f"{where}: every source of a slice must hold the same number of layers")
        out.append(Slice(sources, _params(entry.get("parameters"), rule, None, f"{where}.parameters"),
                         _path(entry.get("base_model"), f"{where}.base_model")))
    return out


def _source(raw: Any, rule: Rule, where: str) -> Source:
    if not isinstance(raw, dict) or not isinstance(raw.get("model"), str):
        raise ParameterError(f"{where} needs 'model: PATH'")
    unknown_keys(raw, ("model", "layer_range", "parameters"), where)
    span = raw.get("layer_range")
    if (not isinstance(span, list) or len(span) != 2 or not all(isinstance(v, int) and not isinstance(v, bool)
                                                                 for v in span) or not 0 <= span[0] < span[1]):
        raise ParameterError(f"{where}.layer_range must be [start, end) with 0 <= start < end, got {span!r}")
    model = _path(raw["model"], f"{where}.model") or ""
    return Source(model, (span[0], span[1]), _params(raw.get("parameters"), rule, model, f"{where}.parameters"))


def _dtype(doc: Mapping[str, Any], key: str, label: str) -> str | None:
    value = doc.get(key)
    if value is not None and value not in MERGEKIT_DTYPES:
        raise ParameterError(f"{label}: {key} {value!r} is not supported (supported: {', '.join(MERGEKIT_DTYPES)})")
    return None if value is None else str(value)


def translate(config: MergekitConfig, merge: Mapping[str, Any], per_model: Sequence[tuple[str, Mapping[str, Any]]],
              tensor: str = "") -> tuple[dict[str, Any], list[float]]:
    """Our method's parameters and weights from mergekit's evaluated values for one tensor."""
    method, label = config.method, config.label
    if method == "slerp":
        if merge["t"] is None:
            raise ParameterError(f"{label}: slerp needs parameter t" + (f" for tensor {tensor!r}" if tensor else "")
                                 + " (no filter entry matched and there is no default)")
        return {"t": float(merge["t"])}, [1.0]
    if method == "passthrough":
        scale = per_model[0][1].get("scale")
        return {"scale": 1.0 if scale is None else float(scale)}, [1.0]
    if method == "model_stock":
        return {"filter_wise": bool(merge["filter_wise"])}, [1.0] * len(per_model)
    weights = []
    for path, p in per_model:
        if p.get("weight") is None:
            raise ParameterError(f"{label}: model {path!r} has no weight (mergekit requires one)")
        weights.append(float(p["weight"]))
    space = "delta" if config.base_is_task else "model"
    if method == "nuslerp":
        return {"row_wise": bool(merge["nuslerp_row_wise"]), "flatten": bool(merge["nuslerp_flatten"]),
                "space": space}, weights
    if method == "multislerp":
        return {"normalize": bool(merge["normalize_weights"]), "eps": float(merge["eps"]), "space": space}, weights
    normalize = bool(merge["normalize"])
    if method == "linear":
        return {"normalize": normalize}, weights
    params: dict[str, Any] = {"lambda": float(merge["lambda"])}
    rescale = bool(merge["rescale"])
    densities = [p["density"] for _, p in per_model]
    if method == "task_arithmetic":
        if rescale:
            raise ParameterError(f"{label}: rescale applies only to sparsified merges")
        return {**params, "normalize": normalize}, weights
    if method == "ties":
        if rescale:
            raise ParameterError(f"{label}: ties with rescale: true (L1 rescale of the trim) is not supported")
        return {**params, "k": [_percent(d, label) for d in densities], "scope": "tensor", "rule": "exact_count",
                "min_keep": 1, "zero_sign": "positive", "disjoint": "mean" if normalize else "sum"}, weights
    if method.startswith("breadcrumbs"):
        return {**params, "k": [_percent(d, label) for d in densities],
                "gamma": [float(min(Decimal(str(p["gamma"])), Decimal(1)) * 100) for _, p in per_model],
                "scope": "tensor", "outliers": "mergekit", "rescale": "l1" if rescale else "none",
                "consensus": method == "breadcrumbs_ties", "normalize": normalize}, weights
    if method.startswith("della"):
        full = [float(d) >= 1 for d in densities]  # mergekit keeps such a tensor untouched
        return {**params, "density": [min(float(d), 1.0) for d in densities],
                "epsilon": [0.0 if f else float(p["epsilon"]) for f, (_, p) in zip(full, per_model)],
                "rescale": rescale, "rescale_to": "l1", "consensus": method == "della",
                "normalize": normalize}, weights
    drop = [float(1 - min(Decimal(str(_positive(d, label))), Decimal(1))) for d in densities]
    params |= {"p": drop, "rescale": "l1" if rescale else "none"}
    if method == "dare_linear":
        return {**params, "normalize": normalize}, weights
    return {**params, "trim": False, "scope": "tensor", "zero_sign": "positive",
            "disjoint": "mean" if normalize else "sum"}, weights


def _positive(density: Any, where: str) -> float:
    if not Decimal(str(density)) > 0:
        raise ParameterError(f"{where}: density must be > 0, got {density}")
    return float(density)


def _percent(density: Any, where: str) -> float:
    return float(min(Decimal(str(_positive(density, where))), Decimal(1)) * 100)


def _recipe(config: MergekitConfig) -> Recipe:
    """The Recipe; for a config without slices, gradients or filters its fields run it as they are."""
    ours = OURS.get(config.method, config.rule.ours)
    dtype = config.out_dtype or config.dtype
    options = {"dtype": dtype} if dtype else {}
    slice_ = config.slices[0]
    tasks = [s for s in slice_.sources if not config.base_is_task or s.model != config.base]
    if not tasks:
        raise ParameterError(f"{config.label}: no model to merge besides the base")
    base = config.base if config.base_is_task else None
    if not config.uniform():
        return Recipe(ours, base, [s.model for s in tasks], {}, None, None, {}, options, "mergekit", config)
    merge = {name: config.value(name, None, "", 0.0, slice_) for name in config.rule.merge}
    per_model = [(s.model, {n: config.value(n, s.model, "", 0.0, slice_) for n in config.rule.per_model})
                 for s in tasks]
    params, weights = translate(config, merge, per_model)
    return Recipe(ours, base, [s.model for s in tasks], params, weights, None, {}, options, "mergekit", config)
