"""Motion-model checkpoints: safetensors whose metadata rebuild the model from the file alone.

Metadata keys: ``mergekit_dpt`` (the provenance record, kind ``motion_model``),
``mergekit_dpt.motion_config`` (the :class:`MotionConfig` as JSON), ``mergekit_dpt.motion_data``
(the data spec it was trained on, so later stages can default to it) and ``mergekit_dpt.groups``
(the layer groups embed, L0.., G0.., plan_decoder, pred_decoder for the analysis).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch

from mergekit_dpt.analysis.groups import GROUPS_METADATA_KEY
from mergekit_dpt.errors import CheckpointError, KeyMismatchError, ShapeMismatchError, format_names
from mergekit_dpt.io import open_checkpoint, save_file
from mergekit_dpt.motion.model import MotionConfig, UnifiedMotionModel, layer_groups
from mergekit_dpt.provenance import provenance, read_provenance

CONFIG_KEY = "mergekit_dpt.motion_config"
DATA_KEY = "mergekit_dpt.motion_data"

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
    raw = meta.get(CONFIG_KEY)
    if raw is None:
        raise CheckpointError(
            f"{path}: no {CONFIG_KEY!r} metadata; it is not a motion-model checkpoint written by "
            "`dptmerge motion` (or mergekit_dpt.motion.save_model)"
        )
    try:
        return MotionConfig.from_dict(json.loads(raw))
    except (json.JSONDecodeError, TypeError) as exc:
        raise CheckpointError(f"{path}: unreadable {CONFIG_KEY!r} metadata ({exc})") from exc


def training_data(meta: dict[str, str]) -> dict[str, Any] | None:
    """The data spec (as a dict) the checkpoint was trained on, if recorded."""
    raw = meta.get(DATA_KEY)
    value = json.loads(raw) if raw else None
    return value if isinstance(value, dict) else None


def load_model(path: PathLike, device: str | torch.device = "cpu") -> UnifiedMotionModel:
    """Rebuild the model from a checkpoint file alone (config from its metadata), in eval mode."""
    with open_checkpoint(path) as ckpt:
        meta = dict(ckpt.metadata())
        model = UnifiedMotionModel(model_config(meta, path))
        expected = model.state_dict()
        missing = sorted(set(expected) - set(ckpt.keys()))
        unexpected = sorted(set(ckpt.keys()) - set(expected))
        if missing or unexpected:
            raise KeyMismatchError(
                f"{path}: tensors do not match its motion config; missing {format_names(missing)}; "
                f"unexpected {format_names(unexpected)}",
                missing,
                unexpected,
            )
        state = {}
        for name, ref in expected.items():
            tensor = ckpt.get_tensor(name)
            if tensor.shape != ref.shape:
                raise ShapeMismatchError(f"{path}: {name} has shape {tuple(tensor.shape)}, expected {tuple(ref.shape)}")
            state[name] = tensor
    model.load_state_dict(state)
    return model.to(device).eval()


def provenance_of(path: PathLike) -> dict[str, Any] | None:
    return read_provenance(read_metadata(path))
