"""Motion-model checkpoints: safetensors whose metadata rebuild the model from the file alone.

Metadata keys: ``mergekit_dpt`` (the provenance record, kind ``motion_model``),
``mergekit_dpt.motion_config`` (the :class:`MotionConfig` as JSON), ``mergekit_dpt.motion_data``
(the data spec it was trained on, so later stages can default to it) and ``mergekit_dpt.groups``
(the layer groups embed, L0.., G0.., plan_decoder, pred_decoder for the analysis).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch

from mergekit_dpt.errors import (
    CheckpointError,
    KeyMismatchError,
    NonFiniteError,
    ShapeMismatchError,
    format_names,
)
from mergekit_dpt.groups import GROUPS_METADATA_KEY
from mergekit_dpt.io import open_checkpoint, save_file
from mergekit_dpt.motion.model import MotionConfig, UnifiedMotionModel, layer_groups, weight_count
from mergekit_dpt.provenance import provenance

CONFIG_KEY = "mergekit_dpt.motion_config"
DATA_KEY = "mergekit_dpt.motion_data"
SIZE_SLACK = 1_000_000  # parameters a config may need beyond twice what the file holds before it is refused

PathLike = str | os.PathLike[str]


def save_model(
    model: UnifiedMotionModel,
    path: PathLike,
    *,
    data: dict[str, Any] | None = None,
    protect: Iterable[PathLike] = (),
    **record: Any,
) -> Path:
    """Write the model's parameters and metadata; ``record`` adds JSON fields to the provenance."""
    cfg = model.config
    meta = provenance(kind="motion_model", config=cfg.to_dict(), data=data, **record)
    meta[CONFIG_KEY] = json.dumps(cfg.to_dict(), sort_keys=True)
    meta[GROUPS_METADATA_KEY] = json.dumps([list(g) for g in layer_groups(cfg)])
    if data is not None:
        meta[DATA_KEY] = json.dumps(data, sort_keys=True)
    tensors = {k: v.detach() for k, v in model.state_dict().items()}
    save_file(tensors, path, meta, protect=protect)
    return Path(path)


def read_metadata(path: PathLike) -> dict[str, str]:
    with open_checkpoint(path) as ckpt:
        return dict(ckpt.metadata())


def model_config(meta: dict[str, str], path: PathLike) -> MotionConfig:
    """The :class:`MotionConfig` in a checkpoint's metadata; CheckpointError naming the file if absent or bad."""
    raw = meta.get(CONFIG_KEY)
    if raw is None:
        raise CheckpointError(
            f"{path}: no {CONFIG_KEY!r} metadata; it is not a motion-model checkpoint written by "
            "`dptmerge motion` (or mergekit_dpt.motion.save_model)"
        )
    try:
        return MotionConfig.from_dict(json.loads(raw))
    except (ValueError, TypeError, RecursionError) as exc:  # JSONDecodeError and ParameterError are ValueErrors
        raise CheckpointError(
            f"{path}: its {CONFIG_KEY!r} metadata is no valid motion config ({exc}); the file was damaged or "
            "edited: use the checkpoint `dptmerge motion` wrote"
        ) from None


def training_data(meta: dict[str, str], path: PathLike = "checkpoint") -> dict[str, Any] | None:
    """The data spec (as a dict) the checkpoint was trained on, if recorded; CheckpointError if unreadable."""
    raw = meta.get(DATA_KEY)
    if not raw:
        return None
    try:
        value = json.loads(raw)
    except (ValueError, RecursionError) as exc:
        raise CheckpointError(f"{path}: its {DATA_KEY!r} metadata is not JSON ({exc}); pass --data") from None
    if not isinstance(value, dict):
        raise CheckpointError(f"{path}: its {DATA_KEY!r} metadata is no data spec (a JSON object); pass --data")
    return value


def load_model(path: PathLike, device: str | torch.device = "cpu") -> UnifiedMotionModel:
    """Rebuild the model from a checkpoint file alone (config from its metadata), in eval mode.

    A config that needs far more weights than the file holds is refused before the model is built (so
    a damaged config cannot allocate much more than the file's size); then names and shapes must
    match, and every tensor must be floating point and finite.
    """
    with open_checkpoint(path) as ckpt:
        cfg = model_config(dict(ckpt.metadata()), path)
        found = {k: tuple(ckpt.shape(k)) for k in ckpt.keys()}
        held = sum(math.prod(s) for s in found.values())
        if weight_count(cfg) > 2 * held + SIZE_SLACK:  # else build it, and name what is missing
            raise ShapeMismatchError(f"{path}: its motion config needs at least {weight_count(cfg):,} parameters "
                                     f"but the file holds {held:,}; tensors and config do not belong together")
        model = UnifiedMotionModel(cfg)
        _check_tensors(path, {k: tuple(v.shape) for k, v in model.state_dict().items()}, found)
        state = {name: _checked(path, name, ckpt.get_tensor(name)) for name in found}
    model.load_state_dict(state)
    return model.to(device).eval()


def _check_tensors(path: PathLike, expected: dict[str, tuple[int, ...]], found: dict[str, tuple[int, ...]]) -> None:
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    if missing or unexpected:
        parts = [f"{what} {format_names(names)}" for what, names in (("missing", missing), ("unexpected", unexpected))
                 if names]
        raise KeyMismatchError(f"{path}: tensors do not match its motion config; {'; '.join(parts)}", missing,
                               unexpected)
    for name, shape in expected.items():
        if found[name] != shape:
            raise ShapeMismatchError(f"{path}: {name} has shape {found[name]}, its motion config needs {shape}")


def _checked(path: PathLike, name: str, tensor: torch.Tensor) -> torch.Tensor:
    if not tensor.is_floating_point():
        raise CheckpointError(f"{path}: {name} is {tensor.dtype}; a motion model holds floating-point tensors only")
    if not bool(torch.isfinite(tensor).all()):
        raise NonFiniteError(f"{path}: {name} holds NaN or Inf; the model cannot be used (retrain it, or take "
                             "an earlier checkpoint)")
    return tensor
