"""A recipe's merge result: the files mergekit writes beside the tensors, and the provenance record.

The record of a recipe's output says what the recipe was, not only what its first tensor resolved
to: ``recipe`` holds the file, the sha256 of its text, the document as written, every model
reference (with its content fingerprint; for ``MODEL+LORA`` the model's and the adapter's), and, for
a config whose parameters vary by tensor (gradients, filters, slices), one entry per group of
tensors that resolve to the same parameters and weights (``groups``: parameters, weights, tensors).
The top-level ``parameters`` then holds only the values every group shares.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mergekit_dpt.merge.api import MergeResult
from mergekit_dpt.merge.recipes.common import Recipe
from mergekit_dpt.merge.recipes.models import identity, model_path

if TYPE_CHECKING:
    from mergekit_dpt.merge.recipes.layout import Layout
    from mergekit_dpt.merge.recipes.mergekit_config import MergekitConfig

TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "tokenizer.model", "special_tokens_map.json",
                   "vocab.json", "merges.txt", "added_tokens.json")
Resolve = Callable[[str], tuple[Any, tuple[float, ...]]]


class RecipeResult(MergeResult):
    """A recipe's result: closes the checkpoints behind its views, writes mergekit's side files, and
    records the recipe in the output's provenance."""

    def __init__(self, plan: Any, recipe: Recipe, layout: Layout | None, resolve: Resolve | None = None) -> None:
        super().__init__(plan)
        self.recipe = recipe
        self.config: MergekitConfig | None = recipe.config
        self.layout = layout
        self._resolve = resolve

    def close(self) -> None:
        super().close()
        if self.layout is not None:
            self.layout.close()

    def record(self) -> dict[str, Any]:
        record = super().record()
        entry = recipe_entry(self.recipe, self.layout)
        if self.layout is not None and self._resolve is not None:
            groups = tensor_groups(self.layout, self._resolve, set(self.inputs.keys))
            entry["groups"] = groups
            record["parameters"] = shared_parameters(groups)
        record["recipe"] = entry
        return record

    def _side_files(self, folder: bool) -> tuple[list[Path], dict[str, bytes]]:
        config = self.config
        if not folder or config is None:
            return super()._side_files(folder)
        if self.layout is None and not (config.tokenizer_source or config.chat_template):
            return super()._side_files(folder)
        return side_files_of(config, self.layout, self.plan.dtype)


def recipe_entry(recipe: Recipe, layout: Layout | None) -> dict[str, Any]:
    """The recipe as written: format, file, text sha256, the document, and each model's identity."""
    entry: dict[str, Any] = {"format": recipe.source, "sha256": recipe.text_sha256, "document": recipe.document}
    if recipe.config is not None:
        entry["file"] = recipe.config.label
    if layout is not None:
        entry["models"] = {ref: identity(store) for ref, store in layout.stores.items()}
    if recipe.adapters:
        entry["adapters"] = dict(recipe.adapters)
    return entry


def tensor_groups(layout: Layout, resolve: Resolve, merged: set[str]) -> list[dict[str, Any]]:
    """The merged tensors grouped by their resolved parameters and weights, in output order."""
    from mergekit_dpt.merge.params import params_to_json

    groups: dict[str, dict[str, Any]] = {}
    for p in layout.planned:
        if p.name not in merged:
            continue
        params, weights = resolve(p.name)
        as_json = params_to_json(params)
        sig = json.dumps([as_json, list(weights)], sort_keys=True, default=str)
        group = groups.setdefault(sig, {"parameters": as_json, "weights": list(weights), "tensors": []})
        group["tensors"].append(p.name)
    return list(groups.values())


def shared_parameters(groups: list[dict[str, Any]]) -> dict[str, Any]:
    """The parameter values every group has in common (the rest are in ``recipe.groups``)."""
    if not groups:
        return {}
    first = groups[0]["parameters"]
    return {k: v for k, v in first.items() if all(g["parameters"].get(k) == v for g in groups[1:])}


def side_files_of(config: MergekitConfig, layout: Layout | None, dtype: str) -> tuple[list[Path], dict[str, bytes]]:
    """What mergekit writes beside the tensors: the base's (or first model's) files, config.json with the
    output's layer count, vocabulary size and dtype, the tokenizer of ``tokenizer_source``,
    ``chat_template`` set."""
    from mergekit_dpt.io import side_files
    from mergekit_dpt.io.sidefiles import json_bytes, with_dtype

    first = Path(model_path(config.base or config.models()[0]))
    tok = first if config.tokenizer_source in (None, "base") else Path(model_path(str(config.tokenizer_source)))
    copy = [p for p in (side_files(first) if first.is_dir() else []) if p.name not in TOKENIZER_FILES]
    copy += [tok / n for n in TOKENIZER_FILES if (tok / n).is_file()]
    extra: dict[str, bytes] = {}
    source = first / "config.json"
    if source.is_file():
        doc = json.loads(source.read_text(encoding="utf-8"))
        if layout is not None:
            layers = 1 + max((p.layer for p in layout.planned if p.layer is not None), default=-1)
            doc.update({k: layers for k in ("num_hidden_layers", "n_layer") if k in doc})
            if layout.vocabulary is not None and "vocab_size" in doc:
                doc["vocab_size"] = layout.vocabulary.size
        extra["config.json"] = json_bytes(doc if dtype == "same" else with_dtype(doc, dtype))
    template = tok / "tokenizer_config.json"
    if config.chat_template and template.is_file():
        doc = json.loads(template.read_text(encoding="utf-8"))
        doc["chat_template"] = config.chat_template
        extra["tokenizer_config.json"] = json_bytes(doc)
    return [p for p in copy if p.name not in extra], extra
