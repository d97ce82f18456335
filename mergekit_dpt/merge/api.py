"""The Python face of ``dptmerge merge``: :func:`merge`, :func:`write_merge`, :class:`MergeResult`.

::

    from mergekit_dpt.merge import merge, write_merge

    result = merge("sparse", "base.safetensors", ["plan.safetensors", "pred.safetensors"], k=1)
    result["layers.0.attn.weight"]          # computed on demand (global statistics once, lazily)
    result.save("merged.safetensors")       # streamed, atomic, with provenance metadata
    write_merge("ties", "base.safetensors", inputs, "out/", k=20, scope="tensor", **{"lambda": 0.5})

Inputs are checkpoint paths (any format ``open_checkpoint`` reads, HF folders included), task-vector
files, :class:`~mergekit_dpt.taskvector.TaskVector` objects or in-memory state dicts; the base is a
path or a state dict. Method parameters are keyword arguments, validated by the method's schema
(``lambda`` may be spelled ``lam``); everything is validated before any file is opened.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import torch

from mergekit_dpt.checks import check_choice, compile_filters
from mergekit_dpt.devices import parse_device
from mergekit_dpt.errors import ParameterError
from mergekit_dpt.io import CheckpointWriter, side_files
from mergekit_dpt.merge.engine import Piece, TensorMerger, can_fold, compute_statistics
from mergekit_dpt.merge.params import params_to_json, parse_params
from mergekit_dpt.merge.plan import DTYPES, MergePlan, Progress, TensorParams
from mergekit_dpt.merge.reading import BaseLike, InputLike, InputSet, open_inputs
from mergekit_dpt.merge.registry import MethodSpec, get_method
from mergekit_dpt.merge.stats import Statistics
from mergekit_dpt.merge.summary import MergeSummary, timer
from mergekit_dpt.provenance import METADATA_KEY, provenance
from mergekit_dpt.taskvector.options import InputOptions, resolve

PathLike = str | os.PathLike[str]


def parse_weights(weights: str | Sequence[float] | None, num_tasks: int) -> tuple[float, ...]:
    """``"1,0.5"`` or a sequence (one per task), default 1.0 each."""
    if weights is None:
        return (1.0,) * num_tasks
    items: Sequence[Any] = weights.split(",") if isinstance(weights, str) else weights
    try:
        values = tuple(float(w) for w in items)
    except (TypeError, ValueError):
        raise ParameterError(f"--weights expects {num_tasks} comma-separated numbers, got {weights!r}") from None
    if len(values) != num_tasks or not all(v == v and abs(v) != float("inf") for v in values):
        raise ParameterError(f"--weights needs one finite number per input ({num_tasks}), got {weights!r}")
    return values


def build_plan(
    method: str | MethodSpec,
    base: BaseLike | None,
    inputs: Sequence[InputLike],
    *,
    names: Sequence[str] | None = None,
    weights: str | Sequence[float] | None = None,
    masks: Mapping[str, Any] | None = None,
    seed: int = 0,
    dtype: str = "same",
    task_vectors: bool = False,
    allow_missing: bool = False,
    include: str | None = None,
    exclude: str | None = None,
    params: Mapping[str, Any] | None = None,
    allow_nonfinite: bool = False,
    tensor_params: TensorParams | None = None,
    device: str | torch.device | None = None,
) -> MergePlan:
    """Validate everything (method, parameters, weights, options), then open the inputs.

    ``tensor_params`` (optional) gives each tensor its own parsed parameters and weights (mergekit
    gradients and filters); ``params`` and ``weights`` then describe the merge as a whole.
    ``device``: ``cpu`` (default), ``cuda`` or ``cuda:N`` (see :func:`mergekit_dpt.devices.parse_device`).
    """
    spec = get_method(method)
    num = len(inputs)
    parsed: Any = parse_params(spec.params, dict(params or {}), max(num, 1), spec.name)
    weight_tuple = parse_weights(weights, num)
    need = spec.needs(parsed, weight_tuple)  # cross-parameter checks, and what the parameters need
    check_choice(dtype, DTYPES, "--dtype")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ParameterError(f"--seed must be a non-negative integer, got {seed!r}")
    if need == "masks" and len(masks or {}) != num:
        raise ParameterError(f"method {spec.name!r} with these parameters needs a --mask for every input")
    compile_filters(include, exclude)  # a bad regex is refused before any file opens
    where = parse_device(device)  # so is a device this machine lacks
    opened = open_inputs(inputs, base=base, needs_base=spec.needs_base, names=names, masks=masks,
                         task_vectors=task_vectors, allow_missing=allow_missing, include=include,
                         exclude=exclude, method=spec.name, allow_nonfinite=allow_nonfinite,
                         material_masks=need == "material_masks")
    _warn_inputs(opened)
    return MergePlan(spec, parsed, weight_tuple, seed, opened, dtype, tensor_params, where)


def _warn_inputs(inputs: InputSet) -> None:
    """Say what --allow-missing did, every tensor named."""
    missing = sorted(k for k, reason in inputs.copied.items() if reason == "missing")
    if missing:
        warnings.warn(f"--allow-missing copied {len(missing)} tensor(s) that not every input holds from the base "
                      f"{inputs.base_label}: {', '.join(missing)}", stacklevel=3)
    if inputs.left_out:
        named = "; ".join(f"{k!r} (in {', '.join(v)})" for k, v in inputs.left_out.items())
        warnings.warn(f"--allow-missing left out {len(inputs.left_out)} tensor(s) that the base "
                      f"{inputs.base_label} lacks: {named}", stacklevel=3)



def _file_size(paths: Sequence[Path]) -> int:
    return sum(p.stat().st_size for p in paths if p.is_file())


def _describe(store: Any, label: str) -> dict[str, Any]:
    files = [Path(p) for p in store.files] if store is not None else []
    info: dict[str, Any] = {"path": label, "size": _file_size(files)}
    fingerprint = store.fingerprint() if store is not None else None
    if fingerprint is not None:  # content, not just names and shapes: a base and its fine-tunes differ
        info["fingerprint"] = fingerprint
    return info


def merge_record(plan: MergePlan) -> dict[str, Any]:
    """The provenance fields of a merge (method, parameters, seed, inputs, what was copied)."""
    inputs = plan.inputs
    tasks = []
    for t, w in zip(inputs.tasks, plan.weights):
        store = inputs.base if t.kind == "reference" else t.store  # the reference point is the base itself
        entry = {"name": t.name, "kind": t.kind, "weight": w, **_describe(store, t.label)}
        if t.mask is not None:
            entry["mask"] = t.mask.label
        tasks.append(entry)
    copied: dict[str, list[str]] = {}
    for key, reason in sorted(inputs.copied.items()):
        copied.setdefault(reason, []).append(key)
    record = {
        "method": plan.spec.name, "parameters": params_to_json(plan.params), "weights": list(plan.weights),
        "seed": plan.seed, "dtype": plan.dtype, "base": _describe(inputs.base, inputs.base_label),
        "inputs": tasks, "copied_from_base": copied, "nonfloat_differs": inputs.nonfloat_differs,
        "left_out": inputs.left_out, "allow_nonfinite": inputs.allow_nonfinite,
    }
    return record


class MergeResult(Mapping[str, torch.Tensor]):
    """A merged state dict, computed lazily tensor by tensor (``save`` streams it to disk)."""

    def __init__(self, plan: MergePlan) -> None:
        self.plan = plan
        self._stats: Statistics | None = None

    @property
    def inputs(self) -> InputSet:
        return self.plan.inputs

    def close(self) -> None:
        """Close the input files (the result can no longer be read or saved)."""
        self.inputs.close()

    def __enter__(self) -> MergeResult:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def statistics(self, progress: Progress | None = None) -> Statistics:
        """The whole-model statistics (computed on first use, in streaming passes)."""
        if self._stats is None:
            self._stats = compute_statistics(self.plan, progress)
            _warn_empty_selections(self._stats, [t.name for t in self.inputs.tasks])
        return self._stats

    def __getitem__(self, key: str) -> torch.Tensor:
        inputs = self.inputs
        canonical = inputs.aliases.get(key, key)
        if canonical not in inputs.base.keys():
            raise KeyError(key)
        merger = TensorMerger(self.plan, self.statistics())
        value = merger.merge(canonical) if canonical in set(inputs.keys) else merger.copy(canonical)
        return value.view(inputs.shape(canonical)).clone()

    def __iter__(self) -> Iterator[str]:
        return iter(self.inputs.output_keys())

    def __len__(self) -> int:
        return len(self.inputs.output_keys())

    def task_vector(self) -> MergedDelta:
        """The merged task vector (merged - base) of the merged tensors, computed lazily in float32."""
        return MergedDelta(self)

    def to_dict(self, progress: Progress | None = None) -> dict[str, torch.Tensor]:
        """Every tensor in memory (small models; use :meth:`save` for large ones)."""
        merger = TensorMerger(self.plan, self.statistics(progress))
        return {name: value.clone() for name, value, _ in merger.tensors(progress)}

    def metadata(self) -> dict[str, str]:
        return provenance("merge", **self.record())

    def record(self) -> dict[str, Any]:
        """The provenance fields written into the output (a recipe's result adds the recipe itself)."""
        return merge_record(self.plan)

    def save(self, path: PathLike, *, max_shard_size: int | str | None = None,
             progress: Progress | None = None, overwrite: bool = False) -> MergeSummary:
        """Write the merge as safetensors (a file, or an HF folder for a path without .safetensors).

        An existing ``path`` is replaced only if this toolkit wrote it; ``overwrite`` replaces anything
        else too, moving it aside to ``<name>.replaced-<time>`` (never deleting it).
        """
        start = timer()
        target = Path(os.fspath(path))
        folder = not target.name.endswith(".safetensors")
        copy, written = self._side_files(folder)
        shard = max_shard_size if max_shard_size is not None else ("5GB" if folder else None)
        record = self.record()
        writer = CheckpointWriter(target, self.plan.output_specs(), provenance("merge", **record),
                                  max_shard_size=shard, protect=self.inputs.files(), copy_files=copy,
                                  overwrite=overwrite, extra_files=written)
        fold = self._stats is None and can_fold(self.plan)  # the majority sign collected while merging
        stats = self._fold_statistics(progress) if fold else self.statistics(progress)
        merger = TensorMerger(self.plan, stats)
        if fold:
            merger.start_fold()
        with writer, ThreadPoolExecutor(1, thread_name_prefix="dptmerge-write") as pool:
            pending: Future[None] | None = None
            for piece in merger.pieces(progress, overlap=True, in_pieces=True):
                if pending is not None:
                    pending.result()
                pending = pool.submit(_write, writer, piece)  # pwrite overlaps the next tensor
                if piece.sync:
                    pending.result()
                    pending = None
            if pending is not None:
                pending.result()
            for name, positions, values in merger.finish_fold():  # entries that took the provisional sign
                writer.patch(name, positions, values)
            if fold:
                self._stats = stats
            extra = {"statistics": stats.summary()} if stats.summary() else {}
            if merger.nonfinite:
                extra["nonfinite"] = merger.nonfinite
                _warn_nonfinite(merger.nonfinite)
            if extra:
                meta = json.loads(provenance("merge", **record)[METADATA_KEY])
                writer.update_metadata({METADATA_KEY: json.dumps({**meta, **extra}, sort_keys=True, default=str)})
        return self._summary(writer.files, timer() - start, stats, merger.nonfinite, record["parameters"])

    def _fold_statistics(self, progress: Progress | None) -> Statistics:
        """The statistics but the majority sign, which the merge pass collects (not cached until then)."""
        stats = compute_statistics(self.plan, progress, fold=True)
        _warn_empty_selections(stats, [t.name for t in self.inputs.tasks])
        return stats

    def _side_files(self, folder: bool) -> tuple[list[Path], dict[str, bytes]]:
        """The files written beside the tensors of a folder output: paths to copy, and files from bytes."""
        base_dir = Path(self.inputs.base_label)
        copy = side_files(base_dir) if folder and base_dir.is_dir() else []
        return config_with_dtype(copy, self.plan.dtype)

    def _summary(self, files: Sequence[Path], seconds: float, stats: Statistics,
                 nonfinite: dict[str, dict[str, Any]], parameters: dict[str, Any]) -> MergeSummary:
        """``parameters`` as the provenance records them (a per-tensor recipe: the values every group shares)."""
        inputs = self.inputs
        return MergeSummary(
            method=self.plan.spec.name, parameters=parameters,
            output=[str(f) for f in files], tensors_merged=len(inputs.keys), tensors_copied=len(inputs.copied),
            num_params=sum(inputs.numel(k) for k in inputs.keys), seconds=round(seconds, 3),
            statistics=stats.summary(), skipped=sorted(k for k, r in inputs.copied.items() if r == "missing"),
            left_out=inputs.left_out, nonfinite=nonfinite,
        )


def _write(writer: CheckpointWriter, piece: Piece) -> None:
    """One value of the merge pass: a whole tensor, or a flat part of one at its offset."""
    if piece.start is None:
        writer.write(piece.name, piece.value)
    else:
        writer.write_part(piece.name, piece.value, piece.start)


def _warn_empty_selections(stats: Statistics, names: Sequence[str]) -> None:
    """A task whose top-K keeps no coordinate at all drops out of the merge: say so."""
    for label, per_task in stats.selections.items():
        for name, sel in zip(names, per_task):
            if sel.kept == 0 and sel.n > 0:
                why = (f"K is so small that k = 0 of {sel.n:,}; raise --k" if sel.k == 0 else
                       f"k = {sel.k:,} of {sel.n:,}, but none of its coordinates is eligible (nonzero, in its mask)")
                warnings.warn(f"the {label} top-K keeps no coordinate of task {name!r}, so its task vector drops out "
                              f"of the merge: {why}", stacklevel=4)


def _warn_nonfinite(found: Mapping[str, Mapping[str, Any]]) -> None:
    """One line per cause, every tensor named with its count."""
    by_cause: dict[str, list[str]] = {}
    for key, v in found.items():
        by_cause.setdefault(v["cause"], []).append(f"{key!r} {v['nonfinite']:,} of {v['of']:,}")
    for cause, named in by_cause.items():
        total = sum(v["nonfinite"] for v in found.values() if v["cause"] == cause)
        warnings.warn(f"--allow-nonfinite: wrote {total:,} NaN/Inf values in {len(named)} tensor(s), {cause}: "
                      f"{', '.join(named)}", stacklevel=3)


def merge(
    method: str | MethodSpec,
    base: BaseLike | None,
    inputs: Sequence[InputLike],
    *,
    names: Sequence[str] | None = None,
    weights: str | Sequence[float] | None = None,
    masks: Mapping[str, Any] | None = None,
    seed: int = 0,
    dtype: str | None = None,
    task_vectors: bool = False,
    allow_missing: bool = False,
    include: str | None = None,
    exclude: str | None = None,
    allow_nonfinite: bool = False,
    tensor_params: TensorParams | None = None,
    options: InputOptions | None = None,
    device: str | torch.device | None = None,
    **params: Any,
) -> MergeResult:
    """Merge ``inputs`` onto ``base`` with ``method``; returns a lazy :class:`MergeResult`.

    ``masks`` maps a task (its name, input path or 1-based index) to a DPT mask file or dict.
    ``dtype`` is the output dtype: ``same`` (each tensor's base dtype), ``float32``, ``bfloat16``,
    ``float16``. Parameters not known to the method raise :class:`ParameterError`. NaN/Inf in an
    input, or a merged or cast tensor that overflows, raise :class:`NonFiniteError` unless
    ``allow_nonfinite`` (then they are written, with a warning and a record in the metadata).
    ``tensor_params`` maps a tensor name to its own (parsed parameters, weights); see :func:`build_plan`.
    ``options``: an :class:`~mergekit_dpt.taskvector.options.InputOptions` holding the input options
    (the same object the CLI builds); the keyword arguments of the same names may be given instead.
    ``device``: where tensors are computed, ``cpu`` (default), ``cuda`` or ``cuda:N``.
    """
    opts = resolve(options, base=base, names=names, task_vectors=task_vectors, allow_missing=allow_missing,
                   include=include, exclude=exclude, allow_nonfinite=allow_nonfinite, dtype=dtype)
    plan = build_plan(method, opts.base, inputs, names=opts.names, weights=weights, masks=masks, seed=seed,
                      dtype=opts.dtype or "same", task_vectors=opts.task_vectors, allow_missing=opts.allow_missing,
                      include=opts.include, exclude=opts.exclude, params=params,
                      allow_nonfinite=opts.allow_nonfinite, tensor_params=tensor_params, device=device)
    return MergeResult(plan)


def config_with_dtype(copy: list[Path], dtype: str) -> tuple[list[Path], dict[str, bytes]]:
    """The side files to copy, with a Hugging Face ``config.json`` rewritten to say the output dtype
    (:func:`mergekit_dpt.io.sidefiles.with_dtype`)."""
    config = next((p for p in copy if p.name == "config.json"), None)
    if config is None or dtype == "same":
        return copy, {}
    from mergekit_dpt.io.jsonio import load_json
    from mergekit_dpt.io.sidefiles import json_bytes, with_dtype

    document = load_json(config.read_bytes(), f"{config} is not valid JSON")
    if not isinstance(document, dict):
        return copy, {}
    return [p for p in copy if p is not config], {"config.json": json_bytes(with_dtype(document, dtype))}


class MergedDelta:
    """``merged - base`` of a :class:`MergeResult`, tensor by tensor (e.g. for ``--to-lora``): keys,
    shapes and float32 values; the copied tensors of the base have no delta and are not listed."""

    def __init__(self, result: MergeResult) -> None:
        self._result = result

    def keys(self) -> list[str]:
        return list(self._result.inputs.keys)

    def shape(self, key: str) -> tuple[int, ...]:
        return self._result.inputs.shape(key)

    def __getitem__(self, key: str) -> torch.Tensor:
        base = self._result.inputs.base.get_tensor(key).to(torch.float32)
        return self._result[key].to(torch.float32) - base


def write_merge(
    method: str | MethodSpec,
    base: BaseLike | None,
    inputs: Sequence[InputLike],
    output: PathLike,
    *,
    max_shard_size: int | str | None = None,
    progress: Progress | None = None,
    overwrite: bool = False,
    **kwargs: Any,
) -> MergeSummary:
    """:func:`merge` then :meth:`MergeResult.save` to ``output`` (same options and parameters)."""
    with merge(method, base, inputs, **kwargs) as result:
        return result.save(output, max_shard_size=max_shard_size, progress=progress, overwrite=overwrite)
