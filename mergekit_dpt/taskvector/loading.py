"""Turning command-line inputs into task vectors: fine-tuned checkpoints (against ``--base``) or
task-vector files (recognised from the metadata ``dptmerge extract`` writes)."""

from __future__ import annotations

import itertools
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from mergekit_dpt.adapters import is_adapter, open_adapter
from mergekit_dpt.checks import check_keys, check_shape, filter_keys
from mergekit_dpt.errors import BaseMismatchError, CheckpointError, KeyMismatchError, ParameterError, format_names
from mergekit_dpt.provenance import base_identity, read_provenance
from mergekit_dpt.taskvector.adapted import AdaptedModel, adapted_delta, open_adapted
from mergekit_dpt.taskvector.deltas import DeltaSource, FinetunedDelta, StoredDelta
from mergekit_dpt.taskvector.stores import TensorStore, store_label
from mergekit_dpt.taskvector.vector import TaskVector, VectorDelta

TASK_VECTOR_KIND = "task_vector"
PathLike = str | os.PathLike[str]


@dataclass(frozen=True)
class LoadedVector:
    """One input: its delta source, the same as a task vector, and its metadata."""

    name: str
    source: DeltaSource
    vector: TaskVector  # the source as a task vector (``info`` records tensors only one side holds)
    metadata: Mapping[str, str]

    @property
    def label(self) -> str:
        """The file (or ``<state dict N>``), for messages."""
        return self.source.label

    @property
    def reader(self) -> Any:
        """The checkpoint (or DictStore) the input is read from; None for TaskVector inputs."""
        return self.source.store


@dataclass(frozen=True)
class LoadedInputs:
    vectors: list[LoadedVector]
    keys: list[str]  # tensor names analysed / merged (common to every input)
    skipped: list[str] = field(default_factory=list)  # names left out by allow_missing
    base: Any = None  # the base reader, when one was given


def is_task_vector(metadata: Mapping[str, str]) -> bool:
    record = read_provenance(metadata)
    return record is not None and record.get("kind") == TASK_VECTOR_KIND


def check_base(record: Mapping[str, Any] | None, base: Any, label: str) -> None:
    """BaseMismatchError when a task-vector file was extracted against another base."""
    recorded = (record or {}).get("base") or {}
    fingerprint = recorded.get("fingerprint")
    if fingerprint is None or base.fingerprint() is None:  # an in-memory base has no fingerprint
        return
    if fingerprint != base.fingerprint():
        raise BaseMismatchError(
            f"{label} is a task vector of base {recorded.get('name', '?')!r} "
            f"({recorded.get('num_params', '?')} parameters), but --base is {base.path} "
            f"({base.num_params()} parameters) with different contents; pass the base it was extracted from"
        )


def default_names(paths: Sequence[str]) -> list[str]:
    stems = [Path(p).name.split(".")[0] or f"task{i}" for i, p in enumerate(paths)]
    return [s if stems.count(s) == 1 else f"{s}{i}" for i, s in enumerate(stems)]


def parse_names(names: str | Sequence[str] | None, count: int) -> list[str] | None:
    if names is None:
        return None
    items = [n.strip() for n in names.split(",")] if isinstance(names, str) else list(names)
    if len(items) != count or any(not n for n in items) or len(set(items)) != len(items):
        raise ParameterError(f"--names needs {count} distinct comma-separated names, got {names!r}")
    return items


def load_inputs(
    inputs: Sequence[PathLike | TaskVector | Mapping[str, Any]],
    *,
    base: PathLike | TensorStore | Mapping[str, Any] | None = None,
    names: Sequence[str] | None = None,
    task_vectors: bool = False,
    allow_missing: bool = False,
    include: str | None = None,
    exclude: str | None = None,
) -> LoadedInputs:
    """Resolve every input to a task vector over one common, filtered key set.

    Inputs are checkpoint paths, :class:`TaskVector` objects or in-memory state dicts (fine-tuned
    models, compared against ``base``); ``base`` is a path, a :class:`TensorStore` or a state dict.
    """
    labels = [_label(item, n) for n, item in enumerate(inputs)]
    task_names = list(names) if names is not None else default_names(labels)
    base_reader = open_input(base, "<base>") if base is not None else None
    loaded = [_load_one(name, item, label, base_reader, task_vectors)
              for name, item, label in zip(task_names, inputs, labels)]
    if base_reader is None and not task_vectors:
        _refuse_finetunes([v for v in loaded if v.source.kind == "stored" and not is_task_vector(v.metadata)])
    _warn_duplicates(loaded)
    keys, skipped = _common_keys(loaded, allow_missing)
    tied = _aliases(base_reader, loaded)
    keys = filter_keys([k for k in keys if k not in tied], include, exclude)  # a tied weight counts once
    _check_shapes(loaded, keys)
    return LoadedInputs(loaded, keys, skipped, base_reader)


def _load_one(name: str, item: Any, label: str, base: Any, task_vectors: bool) -> LoadedVector:
    """One input as a delta source: a TaskVector, a task-vector file, or a fine-tune of ``base``."""
    if isinstance(item, TaskVector):
        return LoadedVector(name, VectorDelta(item, label), item, {})
    if isinstance(item, AdaptedModel):
        return _load_adapted(name, item, label, base)
    if isinstance(item, (str, os.PathLike)) and is_adapter(item):
        return _load_adapter(name, item, label, base)
    reader = open_input(item, label)
    meta = reader.metadata()
    if is_task_vector(meta) or base is None:  # without a base, files are task vectors (see _refuse_finetunes)
        if base is not None:
            check_base(read_provenance(meta), base, label)
        source: DeltaSource = StoredDelta(reader, label)
        return LoadedVector(name, source, TaskVector.from_source(source), meta)
    source = FinetunedDelta(reader, base, label)
    return LoadedVector(name, source, _diff_vector(base, reader, source), meta)


FINETUNE_RATIO = 0.5  # ||a - b|| / ||a|| below this on the sample: two fine-tunes of one base
_SAMPLE_TENSORS, _SAMPLE_VALUES = 16, 1 << 16


def _refuse_finetunes(plain: Sequence[LoadedVector]) -> None:
    """Files without task-vector metadata are taken as task vectors, unless two of them look like
    fine-tuned weights of one model: on a sample of tensors (the largest shared ones, their first
    values) ||a - b|| is a small fraction of ||a||, which task vectors of different tasks rarely are."""
    for first, other in itertools.pairwise(plain):
        ratio = _distance_ratio(first.source.store, other.source.store)
        if ratio is not None and ratio < FINETUNE_RATIO:
            raise CheckpointError(
                f"{first.label} and {other.label} look like fine-tuned weights of one model, not task vectors "
                f"(on a sample of tensors, ||a - b|| is {ratio:.1%} of ||a||). Pass --base BASE (the model they "
                f"were fine-tuned from), or --task-vectors if they really are task vectors")


def _distance_ratio(a: Any, b: Any) -> float | None:
    shared = [k for k in a.keys() if k in b.keys() and a.dtype(k).is_floating_point
              and b.dtype(k).is_floating_point and tuple(a.shape(k)) == tuple(b.shape(k))]
    shared.sort(key=lambda k: (-math.prod(a.shape(k)), k))
    diff = norm = 0.0
    for key in shared[:_SAMPLE_TENSORS]:
        stop = min(math.prod(a.shape(key)), _SAMPLE_VALUES)
        x = a.read_range(key, 0, stop).to(torch.float64)
        y = b.read_range(key, 0, stop).to(torch.float64)
        diff += float(torch.sum((x - y) ** 2))
        norm += float(torch.sum(x * x))
    if norm == 0.0 or not math.isfinite(diff + norm):
        return None
    return math.sqrt(diff / norm)


def _load_adapter(name: str, path: PathLike, label: str, base: Any) -> LoadedVector:
    """A PEFT adapter: a lazy store of its deltas over the base's tensors (formed one at a time)."""
    if base is None:
        raise CheckpointError(f"{label} is a PEFT adapter: its task vector is defined against the model it was "
                              "trained on; pass --base BASE (that model's checkpoint)")
    store = open_adapter(path, base)
    source = StoredDelta(store, label)
    return LoadedVector(name, source, TaskVector.from_source(source), store.metadata())


def _load_adapted(name: str, model: AdaptedModel, label: str, base: Any) -> LoadedVector:
    """A full model written BASE+ADAPTER: its delta against the merge base (see taskvector.adapted)."""
    if base is None:
        raise CheckpointError(f"{label} is a model given as BASE+ADAPTER: its task vector needs the merge base; "
                              "pass --base BASE (the model to measure it from)")
    source = adapted_delta(base, model, label)
    try:  # on another base: keys and shapes checked as for a fine-tune (allow_missing applies)
        if isinstance(source, FinetunedDelta):
            vector = _diff_vector(base, source.store, source)
        else:
            vector = TaskVector.from_source(source)
        meta = source.store.metadata()
    except BaseException:
        source.close()
        raise
    return LoadedVector(name, source, vector, meta)


def _warn_duplicates(loaded: Sequence[LoadedVector]) -> None:
    """An input given twice (whatever the spelling of its path) counts twice: say so."""
    seen: dict[str, str] = {}
    for v in loaded:
        files = v.source.files()
        try:
            ident = ",".join(sorted(f"{os.stat(f).st_dev}:{os.stat(f).st_ino}" for f in files)) if files else None
        except OSError:
            ident = None
        if ident is not None and ident in seen:
            warnings.warn(f"{v.label} is given twice (also as {seen[ident]}); it counts twice", stacklevel=4)
        elif ident is not None:
            seen[ident] = v.label


def _aliases(base: Any, loaded: Sequence[LoadedVector]) -> set[str]:
    """Names that alias another tensor (tied weights) in the base or in any input."""
    names: set[str] = set(base.aliases) if base is not None else set()
    for v in loaded:
        if v.reader is not None:
            names |= set(v.reader.aliases)
    return names


def _label(item: object, index: int) -> str:
    if isinstance(item, TaskVector):
        return f"<task vector {index}>"
    if isinstance(item, Mapping):
        return f"<state dict {index}>"
    if isinstance(item, AdaptedModel):
        return item.label
    return str(item)


def open_input(item: Any, label: str) -> Any:
    """A reader for a path, a store passed through, or a DictStore over an in-memory state dict."""
    from mergekit_dpt.io import open_checkpoint
    from mergekit_dpt.taskvector.stores import DictStore

    if isinstance(item, (str, os.PathLike)):
        return open_checkpoint(item)
    if isinstance(item, AdaptedModel):
        return open_adapted(item)
    if isinstance(item, Mapping):
        return DictStore(item, label)
    return item


def _diff_vector(base: TensorStore, finetuned: TensorStore, source: FinetunedDelta) -> TaskVector:
    """finetuned - base over the floating tensors both hold (shapes checked; names by the caller)."""
    for key in source.keys():
        check_shape(key, finetuned.shape(key), base.shape(key), source.label, store_label(base))
    extra = sorted(set(finetuned.keys()) - set(base.keys()))
    missing = sorted(set(base.keys()) - set(finetuned.keys()))
    return TaskVector.from_source(source, info={"base": store_label(base), "finetuned": source.label,
                                                "missing_from_finetuned": missing, "not_in_base": extra})


def _common_keys(loaded: Sequence[LoadedVector], allow_missing: bool) -> tuple[list[str], list[str]]:
    sets = [set(v.vector.keys()) for v in loaded]
    for v in loaded:
        for problem in ("missing_from_finetuned", "not_in_base"):
            if v.vector.info.get(problem) and not allow_missing:
                missing_side = problem == "missing_from_finetuned"
                what = "lacks tensors of the base" if missing_side else "has tensors the base lacks"
                names = v.vector.info[problem]
                raise KeyMismatchError(
                    f"{v.label} {what}: {format_names(names)}. Pass --allow-missing to use only the shared tensors.",
                    names if problem == "missing_from_finetuned" else (),
                    names if problem == "not_in_base" else (),
                )
    common = set.intersection(*sets) if sets else set()
    union = set.union(*sets) if sets else set()
    if common != union and not allow_missing:
        ref = loaded[0]
        for v, keys in zip(loaded[1:], sets[1:]):
            check_keys(sets[0], keys, ref.label, v.label)
    if not common:
        raise KeyMismatchError("the inputs share no floating tensor; nothing to compare")
    skipped = sorted(union - common)
    for v in loaded:
        for problem in ("missing_from_finetuned", "not_in_base"):
            skipped.extend(n for n in v.vector.info.get(problem, []) if n not in skipped)
    return sorted(common), sorted(set(skipped))


def _check_shapes(loaded: Sequence[LoadedVector], keys: Sequence[str]) -> None:
    ref = loaded[0]
    for v in loaded[1:]:
        for key in keys:
            check_shape(key, v.vector.shape(key), ref.vector.shape(key), v.label, ref.label)


def metadata_of(loaded: LoadedInputs) -> Mapping[str, str]:
    """The first metadata dict among the inputs (and the base), for group rules and the like."""
    for v in loaded.vectors:
        if v.metadata:
            return v.metadata
    if loaded.base is not None:
        return dict(loaded.base.metadata())
    return {}


__all__ = [
    "LoadedInputs", "LoadedVector", "base_identity", "check_base", "filter_keys", "load_inputs", "store_label",
]
