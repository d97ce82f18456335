"""``extract``: write tau = finetuned - base to a task-vector file, streamed tensor by tensor."""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from mergekit_dpt.checks import check_choice, check_finite, filter_keys
from mergekit_dpt.errors import NonFiniteError, ParameterError
from mergekit_dpt.groups import GROUPS_METADATA_KEY
from mergekit_dpt.provenance import METADATA_KEY, provenance
from mergekit_dpt.taskvector.loading import TASK_VECTOR_KIND, base_identity, load_inputs
from mergekit_dpt.taskvector.options import InputOptions, resolve
from mergekit_dpt.taskvector.stores import Buffers

OUTPUT_DTYPES: dict[str, torch.dtype | None] = {
    "float32": torch.float32,
    "float64": torch.float64,
    "bfloat16": torch.bfloat16,
    "float16": torch.float16,
    "same": None,
}


def _check_cast(key: str, tau: torch.Tensor, stored: torch.Tensor, output: str, allow: bool,
                overflowed: dict[str, int]) -> None:
    """A cast to the output dtype must not turn finite values into Inf (an error unless ``allow``)."""
    if stored.dtype == tau.dtype or not stored.is_floating_point() or bool(torch.isfinite(stored).all()):
        return
    bad = int((torch.isfinite(tau) & ~torch.isfinite(stored)).sum())
    if bad == 0:
        return
    if allow:
        overflowed[key] = bad
        return
    raise NonFiniteError(
        f"tensor {key!r} would be written to {output} with {bad:,} of {tau.numel():,} values Inf: overflow in the "
        f"cast to {str(stored.dtype).replace('torch.', '')} (largest finite value "
        f"{torch.finfo(stored.dtype).max:.4g}). Nothing was written; choose a wider --dtype (float32 or bfloat16), "
        f"or pass --allow-nonfinite to write it anyway"
    )


def _warn_overflow(overflowed: dict[str, int]) -> None:
    named = ", ".join(f"{k!r}: {n:,}" for k, n in overflowed.items())
    warnings.warn(f"--allow-nonfinite: the cast to the output dtype overflowed to Inf in {len(overflowed)} "
                  f"tensor(s): {named}", stacklevel=3)


@dataclass(frozen=True)
class ExtractSummary:
    output: list[Path]
    tensors: int
    num_params: int
    skipped: list[str] = field(default_factory=list)
    max_abs: float = 0.0
    norm: float = 0.0


def parse_dtype(name: str) -> torch.dtype | None:
    check_choice(name, OUTPUT_DTYPES, "--dtype")
    return OUTPUT_DTYPES[name]


def extract(
    base: str | os.PathLike[str],
    finetuned: str | os.PathLike[str],
    output: str | os.PathLike[str],
    *,
    dtype: str | None = None,
    include: str | None = None,
    exclude: str | None = None,
    allow_missing: bool = False,
    allow_nonfinite: bool = False,
    progress: Callable[[int, int], None] | None = None,
    overwrite: bool = False,
    options: InputOptions | None = None,
) -> ExtractSummary:
    """Write ``finetuned - base`` (floating tensors only) to ``output`` with task-vector metadata.

    The metadata identifies the base (name, parameter count, header hash, content fingerprint) so
    later commands recognise the file as a task vector and refuse a mismatched ``--base``. Tied
    aliases of the base are written once (under their first name) and recorded.
    """
    opts = resolve(options, base=base, include=include, exclude=exclude, allow_missing=allow_missing,
                   allow_nonfinite=allow_nonfinite, dtype=dtype, progress=progress)
    return _extract(finetuned, output, opts, overwrite)


def _extract(finetuned: str | os.PathLike[str], output: str | os.PathLike[str], opts: InputOptions,
             overwrite: bool) -> ExtractSummary:
    from mergekit_dpt.io import CheckpointWriter, TensorInfo

    base, include, exclude, progress = opts.base, opts.include, opts.exclude, opts.progress
    if not isinstance(base, (str, os.PathLike)):
        raise ParameterError("extract needs the path of the base checkpoint theta_0 (--base)")
    dtype = opts.dtype or "float32"
    out_dtype = parse_dtype(dtype)
    loaded = load_inputs([finetuned], base=base, allow_missing=opts.allow_missing)
    base_reader = loaded.base
    aliases = dict(base_reader.aliases)
    keys = filter_keys([k for k in loaded.keys if k not in aliases], include, exclude)
    vector = loaded.vectors[0].vector
    meta = provenance(
        TASK_VECTOR_KIND,
        base=base_identity(base_reader),
        finetuned={"path": str(finetuned), "name": Path(finetuned).name},
        dtype=dtype,
        skipped=loaded.skipped,
        tied={a: c for a, c in aliases.items() if c in keys},
        include=include,
        exclude=exclude,
    )
    groups = base_reader.metadata().get(GROUPS_METADATA_KEY) or loaded.vectors[0].metadata.get(GROUPS_METADATA_KEY)
    if groups:
        meta[GROUPS_METADATA_KEY] = groups
    specs = [TensorInfo(k, vector.shape(k), out_dtype or base_reader.dtype(k)) for k in keys]
    buffers = Buffers()
    max_abs, sq = 0.0, 0.0
    overflowed: dict[str, int] = {}
    with CheckpointWriter(output, specs, meta, protect=[base, finetuned], overwrite=overwrite) as writer:
        for i, key in enumerate(keys):
            tau = vector.read_into(key, buffers)
            if not opts.allow_nonfinite:
                check_finite(key, tau, str(finetuned))
            if tau.numel():
                max_abs = max(max_abs, float(tau.abs().max()))
                sq += float(torch.dot(tau.reshape(-1), tau.reshape(-1)))
            stored = tau.to(out_dtype or base_reader.dtype(key))
            _check_cast(key, tau, stored, str(output), opts.allow_nonfinite, overflowed)
            writer.write(key, stored)
            if progress is not None:
                progress(i + 1, len(keys))
        if overflowed:
            _warn_overflow(overflowed)
            record = {**json.loads(meta[METADATA_KEY]), "nonfinite": overflowed}
            writer.update_metadata({METADATA_KEY: json.dumps(record, sort_keys=True, default=str)})
    if loaded.skipped:
        warnings.warn(f"--allow-missing left out {len(loaded.skipped)} tensor(s) that not both checkpoints hold: "
                      f"{', '.join(loaded.skipped)}", stacklevel=2)
    return ExtractSummary(list(writer.files), len(keys), sum(s.numel for s in specs), loaded.skipped, max_abs, sq**0.5)


class _Checked:
    """The deltas of ``keys`` only, each checked for NaN/Inf unless allowed (what ``--to-lora`` writes)."""

    def __init__(self, vector: Any, keys: list[str], label: str, allow_nonfinite: bool) -> None:
        self._vector, self._keys, self._label, self._allow = vector, keys, label, allow_nonfinite

    def keys(self) -> list[str]:
        return list(self._keys)

    def shape(self, key: str) -> tuple[int, ...]:
        return tuple(self._vector.shape(key))

    def __getitem__(self, key: str) -> torch.Tensor:
        value: torch.Tensor = self._vector[key]
        if not self._allow:
            check_finite(key, value, self._label)
        return value


def extract_lora(
    base: str | os.PathLike[str],
    finetuned: str | os.PathLike[str],
    output: str | os.PathLike[str],
    rank: int,
    *,
    min_energy: float | None = None,
    seed: int = 0,
    overwrite: bool = False,
    options: InputOptions | None = None,
    **kwargs: Any,
) -> Any:
    """``finetuned - base`` (a fine-tune, a task-vector file or a PEFT adapter of ``base``: any input
    :func:`load_inputs` reads) written as a PEFT LoRA folder (see :func:`mergekit_dpt.adapters.save_lora`);
    returns its :class:`~mergekit_dpt.adapters.LoraReport`."""
    from mergekit_dpt.adapters import ADAPTER_METADATA_KEY, save_lora

    opts = resolve(options, base=base, **kwargs)
    loaded = load_inputs([finetuned], **opts.reading())
    try:
        aliases = dict(loaded.base.aliases)
        keys = [k for k in loaded.keys if k not in aliases]
        vector = _Checked(loaded.vectors[0].vector, keys, str(finetuned), opts.allow_nonfinite)
        meta = {ADAPTER_METADATA_KEY + ".source": str(finetuned)}
        return save_lora(vector, loaded.base, output, rank, min_energy=min_energy, overwrite=overwrite,
                         metadata=meta, seed=seed, protect=[*loaded.base.files, *loaded.vectors[0].source.files()],
                         progress=opts.progress)
    finally:
        loaded.vectors[0].source.close()
        loaded.base.close()
