"""Which input tensors make each output tensor of a mergekit config, and renamed views of the inputs.

Tensors named ``<prefix>.<layers|h|blocks|layer>.<N>.<rest>`` belong to layer N (Llama, Mistral, Phi:
``model.layers.N``; GPT-2: ``transformer.h.N``). As mergekit plans them:

* the tensors before the layers (embeddings: names with ``embed``, ``wte`` or ``wpe``) come from the
  models of the first slice, the others outside the layers (final norm, head) from the last
  slice's; both with ``t = 0``;
* slice by slice, layer ``a + i`` of each source becomes output layer ``L`` (counting across the
  slices), with ``t = i / (n - 1)`` for a slice of n layers.

A :class:`RenamedStore` serves output names from the input checkpoints (the checkpoint protocol of
:class:`mergekit_dpt.taskvector.stores.DictStore`), so the engine merges slices unchanged.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from mergekit_dpt.errors import KeyMismatchError, ParameterError
from mergekit_dpt.merge.recipes.mergekit_config import MergekitConfig, Slice, Source
from mergekit_dpt.merge.recipes.settings import depth

LAYER = re.compile(r"^(?P<prefix>(?:.*\.)?(?:layers|h|blocks|layer)\.)(?P<index>\d+)\.(?P<rest>.+)$")
PRE = re.compile(r"embed|(^|\.)(wte|wpe)(\.|$)")
LAYER_KEYS = ("num_hidden_layers", "n_layer", "num_layers")


@dataclass(frozen=True)
class Planned:
    """One output tensor: where it comes from and where it sits."""

    name: str
    slice: int  # index of the slice whose parameters apply
    t: float  # mergekit's relative depth (0 outside the layers)
    sources: tuple[tuple[str, str], ...]  # (model, input tensor name), in the slice's source order
    layer: int | None = None  # output layer index, None outside the layers


def split_layer(name: str) -> tuple[str, int, str] | None:
    """(prefix, layer index, rest) of a layer tensor's name, or None outside the layers."""
    m = LAYER.match(name)
    return (m["prefix"], int(m["index"]), m["rest"]) if m else None


def num_layers(store: Any, path: str) -> int:
    """The model's layer count: config.json's ``num_hidden_layers`` (or ``n_layer``), else from its tensor names."""
    config = Path(path) / "config.json"
    if config.is_file():
        doc = json.loads(config.read_text(encoding="utf-8"))
        for key in LAYER_KEYS:
            if isinstance(doc.get(key), int):
                return int(doc[key])
    indices = [p[1] for p in map(split_layer, store.keys()) if p is not None]
    return max(indices) + 1 if indices else 0


def normalized_slices(config: MergekitConfig, counts: Mapping[str, int]) -> list[Slice]:
    """The slices with every layer range filled in (``models:`` covers all layers; the base is added)."""
    if not config.shorthand:
        return config.slices
    sources = [Source(s.model, (0, counts[s.model]), s.params) for s in config.slices[0].sources]
    if config.base is not None and config.base not in [s.model for s in sources]:
        sources.append(Source(config.base, (0, counts[config.base])))
    return [Slice(sources, config.slices[0].params, config.slices[0].base)]


def plan_tensors(slices: Sequence[Slice], names: Mapping[str, Sequence[str]], label: str) -> list[Planned]:
    """Every output tensor of the config, in mergekit's order (before the layers, layers, after)."""
    first, last = slices[0], slices[-1]
    outside = [n for n in names[first.sources[0].model] if split_layer(n) is None]
    pre = [n for n in outside if PRE.search(n)]
    post = [n for n in outside if not PRE.search(n)]
    out = [_outside(n, 0, first, names, label) for n in pre]
    layer = 0
    for index, s in enumerate(slices):
        start, stop = s.sources[0].layer_range or (0, 0)
        for i in range(stop - start):
            out += _layer(s, index, i, layer, depth(i, stop - start), names, label)
            layer += 1
    out += [_outside(n, 0, last, names, label, len(slices) - 1) for n in post]
    return out


def _outside(name: str, t: float, s: Slice, names: Mapping[str, Sequence[str]], label: str,
             index: int = 0) -> Planned:
    for src in s.sources:
        if name not in names[src.model]:
            raise ParameterError(f"{label}: model {src.model!r} has no tensor {name!r}")
    return Planned(name, index, t, tuple((src.model, name) for src in s.sources))


def _layer(s: Slice, index: int, i: int, out_layer: int, t: float, names: Mapping[str, Sequence[str]],
           label: str) -> list[Planned]:
    lead = s.sources[0]
    in_layer = (lead.layer_range or (0, 0))[0] + i
    parts = [p for p in map(split_layer, names[lead.model]) if p is not None and p[1] == in_layer]
    if not parts:
        raise ParameterError(f"{label}: model {lead.model!r} has no layer {in_layer} (layer_range "
                             f"{list(lead.layer_range or ())})")
    prefixes = {src.model: _prefix(names[src.model]) for src in s.sources}
    planned = []
    for prefix, _, rest in parts:
        sources = []
        for src in s.sources:
            name = f"{prefixes[src.model]}{(src.layer_range or (0, 0))[0] + i}.{rest}"
            if name not in names[src.model]:
                raise ParameterError(f"{label}: model {src.model!r} has no tensor {name!r} (layer_range "
                                     f"{list(src.layer_range or ())})")
            sources.append((src.model, name))
        planned.append(Planned(f"{prefix}{out_layer}.{rest}", index, t, tuple(sources), out_layer))
    return planned


def _prefix(names: Sequence[str]) -> str:
    for n in names:
        part = split_layer(n)
        if part is not None:
            return part[0]
    return ""


class RenamedStore:
    """Output names served from input checkpoints: ``name -> (store, input name)`` (read-only view)."""

    format = "view"

    def __init__(self, mapping: Mapping[str, tuple[Any, str]], label: str) -> None:
        self._map = {k: mapping[k] for k in sorted(mapping)}
        self.path = label
        self.files: list[Path] = []
        self.aliases: dict[str, str] = {}

    def __enter__(self) -> RenamedStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<RenamedStore {self.path!r} {len(self)} tensors>"

    def close(self) -> None:
        """The underlying checkpoints are closed by their owner."""

    def keys(self) -> list[str]:
        return list(self._map)

    def __contains__(self, key: object) -> bool:
        return key in self._map

    def __len__(self) -> int:
        return len(self._map)

    def __iter__(self) -> Iterator[str]:
        return iter(self._map)

    def _source(self, key: str) -> tuple[Any, str]:
        try:
            return self._map[key]
        except KeyError:
            raise KeyMismatchError(f"{self.path} has no tensor named {key!r}", missing=[key]) from None

    def info(self, key: str) -> Any:
        from mergekit_dpt.io import TensorInfo

        return TensorInfo(key, self.shape(key), self.dtype(key))

    def shape(self, key: str) -> tuple[int, ...]:
        store, name = self._source(key)
        return tuple(store.shape(name))

    def dtype(self, key: str) -> torch.dtype:
        store, name = self._source(key)
        return store.dtype(name)

    def get_tensor(self, key: str, out: torch.Tensor | None = None) -> torch.Tensor:
        store, name = self._source(key)
        return store.get_tensor(name, out=out)

    def read_range(self, key: str, start: int, stop: int) -> torch.Tensor:
        store, name = self._source(key)
        return store.read_range(name, start, stop)  # every store implements the checkpoint protocol

    def metadata(self) -> dict[str, str]:
        return {}

    def num_params(self) -> int:
        return sum(int(torch.Size(self.shape(k)).numel()) for k in self._map)

    def header_sha256(self) -> str | None:
        return None

    def fingerprint(self) -> str | None:
        return None


@dataclass
class Layout:
    """A config's output tensors, with the opened model checkpoints (headers only until read)."""

    config: MergekitConfig
    stores: dict[str, Any]
    slices: list[Slice]
    planned: list[Planned]
    tasks: list[str]  # the models that are inputs (besides the base), in order
    vocabulary: Any = None  # tokenizer_source: a recipes.vocab.Vocabulary (rows re-indexed by token)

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
