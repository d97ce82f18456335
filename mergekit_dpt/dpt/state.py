"""Resumable training state: one safetensors file, written atomically, no pickles.

A state is a tree of dicts, lists, tuples, numbers, strings and tensors (model copies, masks,
optimiser and scheduler state dicts, RNG states, counters, the log). :func:`write_state` stores every
tensor as a safetensors tensor ``t<i>`` and the tree itself, with tensors replaced by references, as
JSON in a uint8 tensor ``__tree__`` (so a long log cannot outgrow the header). Dict keys keep their
type (optimiser states are keyed by ints), tuples stay tuples. The file goes through
:func:`mergekit_dpt.io.save_file`: a temp file beside the target, fsync, rename, so a run killed at
any moment leaves either the previous state or the new one.
"""

from __future__ import annotations

import json
import os
import random
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mergekit_dpt.errors import CheckpointError
from mergekit_dpt.provenance import provenance

TREE_KEY = "__tree__"
STATE_KIND = "dpt_state"
RESTART_HINT = "to start afresh, delete it or pass another state path"


def encode_tree(obj: Any, tensors: dict[str, torch.Tensor]) -> Any:
    """``obj`` as JSON-able data; tensors move into ``tensors`` and are referenced by name."""
    if isinstance(obj, torch.Tensor):
        key = f"t{len(tensors)}"
        tensors[key] = obj.detach().cpu()
        return {"__tensor__": key}
    if isinstance(obj, Mapping):
        return {"__dict__": [[encode_tree(k, tensors), encode_tree(v, tensors)] for k, v in obj.items()]}
    if isinstance(obj, tuple):
        return {"__tuple__": [encode_tree(v, tensors) for v in obj]}
    if isinstance(obj, list):
        return [encode_tree(v, tensors) for v in obj]
    if isinstance(obj, np.ndarray):
        return {"__ndarray__": obj.tolist(), "dtype": str(obj.dtype)}
    if isinstance(obj, (np.integer, np.floating)):
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"cannot store a {type(obj).__name__} in a DPT state")


def decode_tree(obj: Any, tensors: Mapping[str, torch.Tensor]) -> Any:
    """Inverse of :func:`encode_tree`."""
    if isinstance(obj, list):
        return [decode_tree(v, tensors) for v in obj]
    if not isinstance(obj, dict):
        return obj
    if "__tensor__" in obj:
        return tensors[obj["__tensor__"]]
    if "__dict__" in obj:
        return {_hashable(decode_tree(k, tensors)): decode_tree(v, tensors) for k, v in obj["__dict__"]}
    if "__tuple__" in obj:
        return tuple(decode_tree(v, tensors) for v in obj["__tuple__"])
    if "__ndarray__" in obj:
        return np.asarray(obj["__ndarray__"], dtype=obj["dtype"])
    raise CheckpointError(f"unknown node {sorted(obj)} in a DPT state")


def _hashable(key: Any) -> Any:
    return tuple(_hashable(k) for k in key) if isinstance(key, (list, tuple)) else key


def write_state(path: str | os.PathLike[str], tree: Mapping[str, Any]) -> None:
    """Write ``tree`` to ``path`` atomically (see the module docstring)."""
    from mergekit_dpt.io import save_file

    tensors: dict[str, torch.Tensor] = {}
    encoded = encode_tree(dict(tree), tensors)
    raw = json.dumps(encoded, separators=(",", ":")).encode("utf-8")
    tensors[TREE_KEY] = torch.frombuffer(bytearray(raw), dtype=torch.uint8)
    save_file(tensors, path, provenance(STATE_KIND, step=tree.get("step")))


def read_state(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The tree written by :func:`write_state`; CheckpointError naming ``path`` if it holds none."""
    from mergekit_dpt.io import open_checkpoint

    if Path(path).is_dir():
        raise CheckpointError(f"{path} is a folder, not a DPT state file; pass the state file itself")
    try:
        with open_checkpoint(path) as ckpt:
            ours = TREE_KEY in ckpt
            tensors = {name: ckpt.get_tensor(name) for name in ckpt.keys()} if ours else {}
    except CheckpointError as exc:  # not safetensors, truncated, ...
        raise CheckpointError(f"{exc}; so it is no usable DPT state: {RESTART_HINT}") from None
    if not ours:
        raise CheckpointError(f"{path} is not a DPT training state (no {TREE_KEY!r} tensor); {RESTART_HINT}")
    try:
        raw = bytes(tensors.pop(TREE_KEY).numpy().tobytes())
        tree = decode_tree(json.loads(raw.decode("utf-8")), tensors)
    except (ValueError, KeyError, TypeError, RecursionError) as exc:  # UnicodeDecodeError is a ValueError
        raise CheckpointError(f"{path}: damaged DPT state ({type(exc).__name__}: {_clip(str(exc))}); "
                              f"{RESTART_HINT}") from None
    if not isinstance(tree, dict):
        raise CheckpointError(f"{path}: damaged DPT state (its tree is no mapping); {RESTART_HINT}")
    return tree


def _clip(text: str, limit: int = 160) -> str:
    return text if len(text) <= limit else text[:limit] + "..."


def capture_rng() -> dict[str, Any]:
    """The global RNG states this process draws from: torch (CPU and CUDA), Python, numpy."""
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "python": random.getstate(),
        "numpy": np.random.get_state(legacy=True),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: Mapping[str, Any]) -> None:
    """Inverse of :func:`capture_rng`."""
    torch.set_rng_state(state["torch"])
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(list(state["cuda"]))
