"""``tokenizer_source``: the rows of the vocabulary tensors mapped onto the output tokenizer by token.

As mergekit 0.1.5 does it (``mergekit/tokenizer/build.py``, ``embed.py``), for a config with
``tokenizer_source: base`` (the base model's tokenizer, else the first model's) or ``MODEL`` (that
model's tokenizer):

* each model's vocabulary is read from its ``tokenizer.json`` (added tokens included; a model without
  one is assumed to share the base's vocabulary, as mergekit assumes);
* every vocabulary tensor (embeddings and LM heads: ``embed_tokens``, ``wte``, ``lm_head``,
  ``embed_out``, ``word_embeddings``; their rows are tokens) of every model is re-indexed to the
  output vocabulary: row ``i`` is the model's row of token ``i``'s text;
* a token a model lacks gets, among the models merged into that tensor: the row of the only model
  that has it; zeros when none has it; the base's row when the base is merged into the tensor and has
  it; else the mean of the rows of the models that have it;
* the merge then runs on the re-indexed tensors, and config.json's ``vocab_size`` is the output
  vocabulary's size.

``tokenizer_source: union`` (a merged vocabulary) is refused by the config reader.
"""

from __future__ import annotations

import re
import warnings
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge.recipes.layout import Planned, split_layer
from mergekit_dpt.merge.recipes.models import model_path

VOCAB_TENSOR = re.compile(r"(^|\.)(embed_tokens|wte|lm_head|embed_out|word_embeddings)\.(weight|bias)$")
_CACHED = 4  # default rows kept for this many tensors (every model of a tensor asks for them in turn)


def read_vocab(folder: Path) -> dict[str, int] | None:
    """token -> id from ``folder/tokenizer.json`` (added tokens included); None without that file."""
    path = folder / "tokenizer.json"
    if not path.is_file():
        return None
    try:
        from tokenizers import Tokenizer
    except ImportError:
        raise ParameterError("tokenizer_source needs the tokenizers library: pip install tokenizers") from None
    try:
        vocab: dict[str, int] = Tokenizer.from_file(str(path)).get_vocab(with_added_tokens=True)
    except Exception as exc:  # the library raises a bare Exception on a malformed file
        raise ParameterError(f"cannot read the tokenizer {path}: {exc}") from exc
    return vocab


class Vocabulary:
    """The output vocabulary and, per model, the input row of each output token (-1: the model lacks it)."""

    def __init__(self, out: Mapping[str, int], vocabs: Mapping[str, Mapping[str, int]], base: str | None,
                 label: str) -> None:
        self.size = len(out)
        if sorted(out.values()) != list(range(self.size)):
            raise ParameterError(f"{label}: the tokenizer_source's token ids are not 0..{self.size - 1}; "
                                 f"such a tokenizer is not supported")
        self.base = base
        self.index: dict[str, torch.Tensor] = {}
        for model, vocab in vocabs.items():
            rows = torch.full((self.size,), -1, dtype=torch.long)
            for token, i in out.items():
                rows[i] = vocab.get(token, -1)
            self.index[model] = rows
        self._defaults: OrderedDict[str, tuple[torch.Tensor, torch.Tensor] | None] = OrderedDict()

    def permuted(self, planned: Planned, model: str, stores: Mapping[str, Any]) -> torch.Tensor:
        """The re-indexed tensor of output ``planned.name`` for ``model`` (one of its sources)."""
        names = dict(planned.sources)
        src = _rows(stores[model], names[model], self.index[model], planned.name, model)
        index = self.index[model]
        out = src.new_zeros((self.size, *src.shape[1:]))
        have = index >= 0
        out[have] = src[index[have]]
        if not bool(have.all()):
            defaults = self._default_rows(planned, stores)
            if defaults is not None:
                slot, rows = defaults
                out[~have] = rows[slot[~have]]
        return out

    def _default_rows(self, planned: Planned, stores: Mapping[str, Any]) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(slot of each output token in ``rows`` or -1, the fallback rows of the tokens some source lacks),
        cached for the last few tensors: every source of a tensor asks in turn."""
        if planned.name in self._defaults:
            self._defaults.move_to_end(planned.name)
            return self._defaults[planned.name]
        models = [m for m, _ in planned.sources]
        present = torch.stack([self.index[m] for m in models]) >= 0  # (models, tokens)
        lacking = torch.nonzero(~present.all(dim=0)).flatten()
        result = None
        if lacking.numel():
            names = dict(planned.sources)
            tensors = {m: _rows(stores[m], names[m], self.index[m], planned.name, m) for m in models}
            rows = torch.stack([self._default(int(t), models, present[:, t], tensors) for t in lacking.tolist()])
            slot = torch.full((self.size,), -1, dtype=torch.long)
            slot[lacking] = torch.arange(lacking.numel())
            result = (slot, rows)
        self._defaults[planned.name] = result
        while len(self._defaults) > _CACHED:
            self._defaults.popitem(last=False)
        return result

    def _default(self, token: int, models: Sequence[str], present: torch.Tensor,
                 tensors: Mapping[str, torch.Tensor]) -> torch.Tensor:
        holders = [m for m, has in zip(models, present.tolist()) if has]
        if not holders:
            return torch.zeros_like(tensors[models[0]][0])
        if len(holders) == 1:
            return tensors[holders[0]][int(self.index[holders[0]][token])]
        if self.base is not None and self.base in holders:
            return tensors[self.base][int(self.index[self.base][token])]
        total = torch.zeros_like(tensors[holders[0]][0])
        for m in holders:  # summed in model order, then divided (mergekit's order of operations)
            total = total + tensors[m][int(self.index[m][token])]
        return total / len(holders)


def _rows(store: Any, name: str, index: torch.Tensor, out_name: str, model: str) -> torch.Tensor:
    tensor: torch.Tensor = store.get_tensor(name)
    if index.numel() and int(index.max()) >= tensor.shape[0]:
        raise ParameterError(f"model {model!r}: its tokenizer has token id {int(index.max())} but tensor {name!r} "
                             f"(output {out_name!r}) has only {tensor.shape[0]} rows")
    return tensor


def is_vocab_tensor(name: str) -> bool:
    return split_layer(name) is None and VOCAB_TENSOR.search(name) is not None


def build_vocabulary(config: Any, label: str) -> Vocabulary:
    """The output vocabulary of ``config.tokenizer_source`` and every model's token rows."""
    models = config.models()
    base = config.base or models[0]
    base_vocab = read_vocab(Path(model_path(base)))
    if base_vocab is None:
        raise ParameterError(f"{label}: tokenizer_source needs the base model's tokenizer.json "
                             f"({model_path(base)}/tokenizer.json not found)")
    vocabs: dict[str, Mapping[str, int]] = {}
    for m in models:
        found = base_vocab if m == base else read_vocab(Path(model_path(m)))
        if found is None:
            warnings.warn(f"{label}: {model_path(m)} has no tokenizer.json; assuming the base's vocabulary "
                          f"(as mergekit does)", stacklevel=3)
            found = base_vocab
        vocabs[m] = found
    source = config.tokenizer_source
    if source == "base":
        out = base_vocab
    else:
        read = read_vocab(Path(model_path(str(source))))
        if read is None:
            raise ParameterError(f"{label}: tokenizer_source {source!r} has no tokenizer.json")
        out = read
    return Vocabulary(out, vocabs, config.base, label)


class PermutedTensors:
    """The vocabulary tensors of one model, re-indexed (the store side of a :class:`RenamedStore` entry)."""

    def __init__(self, model: str, vocab: Vocabulary, planned: Mapping[str, Planned], stores: Mapping[str, Any]):
        self.model = model
        self._vocab = vocab
        self._planned = planned
        self._stores = stores

    def _input(self, name: str) -> tuple[Any, str]:
        return self._stores[self.model], dict(self._planned[name].sources)[self.model]

    def shape(self, name: str) -> tuple[int, ...]:
        store, key = self._input(name)
        return (self._vocab.size, *tuple(store.shape(key))[1:])

    def dtype(self, name: str) -> torch.dtype:
        store, key = self._input(name)
        return store.dtype(key)

    def get_tensor(self, name: str, out: torch.Tensor | None = None) -> torch.Tensor:
        value = self._vocab.permuted(self._planned[name], self.model, self._stores)
        if out is None:
            return value
        return out[:value.numel()].view(value.shape).copy_(value)

    def read_range(self, name: str, start: int, stop: int) -> torch.Tensor:
        return self.get_tensor(name).reshape(-1)[start:stop].clone()
