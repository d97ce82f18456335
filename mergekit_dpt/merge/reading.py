"""The inputs of a merge: the base, every task's delta and DPT mask, read tensor by tensor into
reused buffers (fresh allocations page-fault and dominate streaming passes).

:func:`open_inputs` resolves paths, task-vector files, :class:`TaskVector` objects and in-memory
state dicts through :func:`mergekit_dpt.taskvector.loading.load_inputs` (strict names and shapes,
``--allow-missing``, ``--include``/``--exclude``, base checks of task-vector files) and decides, for
every tensor of the base, whether it is merged or copied from the base (and why).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from mergekit_dpt.checks import check_shape, filter_keys
from mergekit_dpt.errors import KeyMismatchError, ParameterError, format_names
from mergekit_dpt.merge.inputset import Fetched, InputSet, TaskInput
from mergekit_dpt.merge.masks import open_mask
from mergekit_dpt.taskvector import TaskVector
from mergekit_dpt.taskvector.deltas import ZeroDelta
from mergekit_dpt.taskvector.loading import default_names, load_inputs, open_input

InputLike = str | os.PathLike[str] | TaskVector | Mapping[str, torch.Tensor]
BaseLike = str | os.PathLike[str] | Mapping[str, torch.Tensor]

__all__ = ["BaseLike", "Fetched", "InputLike", "InputSet", "TaskInput", "open_inputs"]


def open_inputs(
    inputs: Sequence[InputLike],
    *,
    base: BaseLike | None,
    needs_base: bool,
    names: Sequence[str] | None = None,
    masks: Mapping[str, Any] | None = None,
    task_vectors: bool = False,
    allow_missing: bool = False,
    include: str | None = None,
    exclude: str | None = None,
    method: str = "",
    material_masks: bool = False,
    allow_nonfinite: bool = False,
) -> InputSet:
    """Open and check every input (see the module docstring).

    ``material_masks``: a DPT material checkpoint (provenance kind "material") without a ``--mask``
    is restricted to the ``<task>.mask.safetensors`` that DPT writes beside it.
    """
    if not inputs:
        raise ParameterError("merge needs at least one input (a fine-tuned checkpoint or a task vector)")
    if base is None and needs_base:
        raise ParameterError(f"method {method!r} needs --base (the pretrained checkpoint theta_0)")
    reference = base is None
    base_item: Any = inputs[0] if reference else base
    if reference and isinstance(base_item, TaskVector):
        raise ParameterError(f"method {method!r} without --base needs checkpoints as inputs, not task vectors")
    labels = [str(i) if isinstance(i, (str, os.PathLike)) else f"<input {n}>" for n, i in enumerate(inputs)]
    task_names = list(names) if names is not None else default_names(labels)
    rest = list(inputs[1:]) if reference else list(inputs)
    loaded = load_inputs(rest, base=base_item, names=task_names[1:] if reference else task_names,
                         task_vectors=task_vectors, allow_missing=allow_missing, include=include,
                         exclude=exclude) if rest else None
    base_reader = loaded.base if loaded is not None else _open_store(base_item)
    base_label = labels[0] if reference else (str(base) if isinstance(base, (str, os.PathLike)) else "<base>")
    tasks = [TaskInput(v.name, v.source, v.metadata) for v in loaded.vectors] if loaded is not None else []
    if reference:
        tasks.insert(0, TaskInput(task_names[0], ZeroDelta(base_reader, labels[0])))
    _attach_masks(tasks, masks or {}, labels)
    if material_masks:
        _attach_material_masks(tasks)
    opened = _plan_keys(base_reader, base_label, tasks, loaded, allow_missing, include, exclude)
    opened.allow_nonfinite = allow_nonfinite
    return opened


def _open_store(item: Any) -> Any:
    """A path, a state dict, a ``BASE+ADAPTER`` model or a store passed through (as every input is opened)."""
    return open_input(item, "<base>")


def _attach_masks(tasks: list[TaskInput], masks: Mapping[str, Any], labels: Sequence[str]) -> None:
    for spec, source in masks.items():
        index = _task_index(str(spec), tasks, labels)
        if tasks[index].mask is not None:
            raise ParameterError(f"two masks given for task {tasks[index].name!r}")
        tasks[index].mask = open_mask(source)


def _attach_material_masks(tasks: list[TaskInput]) -> None:
    from mergekit_dpt.provenance import read_provenance

    for t in tasks:
        record = read_provenance(t.metadata) or {}
        if t.mask is not None or t.source.finetuned is None or record.get("kind") != "material":
            continue
        path = Path(t.label)
        mask = path.with_name(f"{record.get('task') or path.name.split('.')[0]}.mask.safetensors")
        if mask.is_file():
            t.mask = open_mask(mask)
        else:
            warnings.warn(f"{t.label} is a DPT material but {mask} does not exist; its task vector is not "
                          "restricted to a mask (pass --mask TASK=FILE)", stacklevel=3)


def _task_index(spec: str, tasks: Sequence[TaskInput], labels: Sequence[str]) -> int:
    for i, t in enumerate(tasks):
        if spec in (t.name, t.label, labels[i] if i < len(labels) else None):
            return i
    if spec.isdigit() and 1 <= int(spec) <= len(tasks):
        return int(spec) - 1
    raise ParameterError(
        f"--mask names task {spec!r}, but the tasks are {format_names([t.name for t in tasks])} "
        f"(use a task name, an input path or a 1-based index)"
    )


def _plan_keys(
    base: Any, base_label: str, tasks: list[TaskInput], loaded: Any, allow_missing: bool,
    include: str | None, exclude: str | None,
) -> InputSet:
    aliases = dict(base.aliases)
    floating = [k for k in base.keys() if base.dtype(k).is_floating_point and k not in aliases]
    wanted = filter_keys(floating, include, exclude, require=False)
    merged = set(loaded.keys) if loaded is not None else set(wanted)
    extra = sorted(merged - set(floating) - set(aliases))
    if extra and not allow_missing:
        raise KeyMismatchError(f"the inputs hold tensors that {base_label} lacks: {format_names(extra)}. "
                               "Pass --allow-missing to leave them out.", unexpected=extra)
    missing = sorted(set(wanted) - merged)
    if missing and not allow_missing:
        raise KeyMismatchError(f"{base_label} has tensors that not every input holds: {format_names(missing)}. "
                               "Pass --allow-missing to copy them from the base.", missing=missing)
    keys = sorted(set(wanted) & merged)
    if not keys:
        raise KeyMismatchError("no floating tensor is left to merge (check --include/--exclude and the inputs)")
    copied = _copied_reasons(base, aliases, keys, missing)
    inputs = InputSet(base, base_label, tasks, keys, copied, aliases)
    inputs.left_out = _left_out(base, tasks, loaded, extra)
    _check_shapes(inputs)
    _check_masks(inputs)
    inputs.nonfloat_differs = _nonfloat_disagreements(inputs)
    return inputs


def _left_out(base: Any, tasks: Sequence[TaskInput], loaded: Any, extra: Sequence[str]) -> dict[str, list[str]]:
    """--allow-missing: tensors some input holds that are not written (the base lacks them), with the
    inputs that hold them."""
    if loaded is None:
        return {}
    in_base = set(base.keys())
    holders: dict[str, list[str]] = {}
    for v in loaded.vectors:
        held = set(v.vector.info.get("not_in_base", [])) | set(extra) | set(v.vector.keys())
        for key in sorted(held - in_base):
            holders.setdefault(key, []).append(v.label)
    return dict(sorted(holders.items()))


def _copied_reasons(
    base: Any, aliases: Mapping[str, str], keys: Sequence[str], missing: Sequence[str]
) -> dict[str, str]:
    merged, absent = set(keys), set(missing)
    copied = {}
    for key in base.keys():
        if key in merged:
            continue
        if key in aliases:
            copied[key] = "alias" if aliases[key] in merged else "alias of a copied tensor"
        elif not base.dtype(key).is_floating_point:
            copied[key] = "not floating"
        else:
            copied[key] = "missing" if key in absent else "excluded"
    return copied


def _check_shapes(inputs: InputSet) -> None:
    for t in inputs.tasks:
        for key in inputs.keys:  # the reference point (ZeroDelta) has the base's shapes
            check_shape(key, t.source.shape(key), inputs.shape(key), t.label, inputs.base_label)


def _check_masks(inputs: InputSet) -> None:
    for t in inputs.tasks:
        if t.mask is not None:
            t.mask.check(inputs.keys, {k: inputs.shape(k) for k in inputs.keys}, set(inputs.base.keys()))


def _nonfloat_disagreements(inputs: InputSet) -> list[str]:
    """Integer/bool tensors (copied from the base) whose value differs in a fine-tuned input."""
    differ = []
    for key, reason in inputs.copied.items():
        if reason != "not floating":
            continue
        value = inputs.base.get_tensor(key)
        for t in inputs.tasks:
            ft = t.source.finetuned
            if ft is not None and key in ft.keys() and not torch.equal(ft.get_tensor(key), value):
                differ.append(key)
                break
    if differ:
        warnings.warn(f"integer/bool tensors differ between the inputs and the base; the base values are kept: "
                      f"{format_names(differ)}", stacklevel=3)
    return differ
