"""A PEFT LoRA adapter read as a task vector: the checkpoint protocol over the deltas it makes.

``open_adapter(path, base)`` checks every name and shape against ``base`` from the headers; a delta is
formed only when ``get_tensor`` asks for it, in float32, one tensor at a time:

- LoRA: s * B @ A with s = alpha / r (``use_rslora``: alpha / sqrt(r)), per-module ``rank_pattern`` /
  ``alpha_pattern``, transposed for ``fan_in_fan_out``; conv kernels with a 1x1 B;
- embedding LoRA: s * (B @ A)^T (A: (r, num_embeddings), B: (dim, r), PEFT's layout);
- full tensors (``modules_to_save``, ``bias="all"/"lora_only"``, an embedding's saved ``base_layer``):
  saved - base, with any LoRA of the same tensor added on top (as PEFT loads and merges them);
- ``lora_bias``: s * lora_B.bias on the base's bias;
- DoRA on linear layers: m / ||W + s B A||_row * (W + s B A) - W, W the base weight;
- every other floating tensor of the base: zeros.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from mergekit_dpt.adapters.config import AdapterConfig, AdapterFiles, find_files, read_config
from mergekit_dpt.adapters.names import Plan, Planner
from mergekit_dpt.errors import CheckpointError, KeyMismatchError, ParameterError

if TYPE_CHECKING:
    from mergekit_dpt.io import TensorInfo

ADAPTER_METADATA_KEY = "mergekit_dpt.adapter"  # metadata() entry: JSON summary saying this store is an adapter


def open_adapter(path: str | os.PathLike[str], base: Any) -> LoraStore:
    """Open the PEFT LoRA adapter at ``path`` (folder or weight file) as the task vector it adds to ``base``
    (an opened checkpoint). Raises :class:`~mergekit_dpt.errors.CheckpointError` (or ShapeMismatchError)
    naming the adapter, the tensor and the base for anything that does not fit."""
    from mergekit_dpt.io import open_checkpoint

    files = find_files(path)
    if files is None:
        raise CheckpointError(
            f"{os.fspath(path)} is not a PEFT adapter: expected a folder with adapter_config.json and "
            "adapter_model.safetensors (or adapter_model.bin), or such a weight file with adapter_config.json beside it"
        )
    config = read_config(files)
    adapter = open_checkpoint(files.weights)
    try:
        plans = Planner(str(files.root), config, adapter, base).build()
    except BaseException:
        adapter.close()
        raise
    return LoraStore(files, config, adapter, base, plans)


class LoraStore:
    """The deltas of one LoRA adapter over every floating tensor of its base (checkpoint protocol).

    ``adapted_keys``: the base tensors the adapter changes; ``config``: its typed config. ``close()``
    releases the adapter file (the base belongs to the caller and stays open).
    """

    format = "peft-lora"

    def __init__(self, files: AdapterFiles, config: AdapterConfig, adapter: Any, base: Any,
                 plans: dict[str, Plan]) -> None:
        self.path = files.root
        self.config = config
        self.files: list[Path] = [files.weights, files.config]
        self.aliases: dict[str, str] = {}
        self._adapter_files = files
        self._adapter = adapter
        self._base = base
        self._plans = plans
        self._keys = sorted(k for k in base.keys() if base.dtype(k).is_floating_point)
        self._known = set(self._keys)
        self.adapted_keys: list[str] = [k for k in plans if k in self._known]
        self._last: tuple[str, torch.Tensor] | None = None  # read_range's last formed delta

    def __enter__(self) -> LoraStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<LoraStore {str(self.path)!r} {self.config.variant} adapting {len(self.adapted_keys)} tensors>"

    def close(self) -> None:
        self._last = None
        self._adapter.close()

    def keys(self) -> list[str]:
        return list(self._keys)

    def __contains__(self, key: object) -> bool:
        return key in self._known

    def __len__(self) -> int:
        return len(self._keys)

    def __iter__(self) -> Iterator[str]:
        return iter(self.keys())

    def info(self, key: str) -> TensorInfo:
        from mergekit_dpt.io import TensorInfo

        return TensorInfo(key, self.shape(key), torch.float32)

    def shape(self, key: str) -> tuple[int, ...]:
        self._require(key)
        return tuple(self._base.shape(key))

    def dtype(self, key: str) -> torch.dtype:
        self._require(key)
        return torch.float32

    def plan(self, key: str) -> Plan | None:
        """How the delta of ``key`` is formed (None: the adapter does not touch it)."""
        self._require(key)
        return self._plans.get(key)

    def get_tensor(self, key: str, out: torch.Tensor | None = None) -> torch.Tensor:
        """The delta of base tensor ``key`` in float32 (a fresh tensor, or a view of ``out``'s front).

        The delta is formed in place in the result: beyond it, only the adapter's small factors (and,
        for full tensors and DoRA, the base tensor) are read."""
        shape = self.shape(key)
        target = torch.empty(shape, dtype=torch.float32) if out is None else self._view(out, key, shape)
        plan = self._plans.get(key)
        if plan is None:
            return target.zero_()
        self._fill(plan, target)
        return target

    def _view(self, out: torch.Tensor, key: str, shape: tuple[int, ...]) -> torch.Tensor:
        numel = _numel(shape)
        if out.dtype != torch.float32 or out.dim() != 1 or not out.is_contiguous() or out.numel() < numel:
            raise ParameterError(f"{self.path}: the out buffer for {key!r} must be a contiguous 1-D float32 tensor "
                                 f"of at least {numel} elements, got {out.dtype} {list(out.shape)}")
        return out[:numel].view(shape)

    def read_range(self, key: str, start: int, stop: int) -> torch.Tensor:
        """Elements ``[start, stop)`` of the flattened delta ``key`` (a fresh 1-D tensor).

        A delta cannot be formed in pieces bit for bit, so the whole tensor is formed and the last one
        kept (one dense tensor per store) while ranges of the same key follow: sampling many ranges of
        one tensor forms it once. Tensors the adapter does not touch are zeros, formed for the range.
        """
        numel = _numel(self.shape(key))
        if not 0 <= start <= stop <= numel:
            raise ParameterError(f"{self.path}: range [{start}, {stop}) is outside tensor {key!r} of {numel}")
        if key not in self._plans:
            return torch.zeros(stop - start, dtype=torch.float32)
        if self._last is None or self._last[0] != key:
            self._last = None  # release the previous tensor before forming the next
            self._last = (key, self.get_tensor(key).reshape(-1))
        return self._last[1][start:stop].clone()

    def metadata(self) -> dict[str, str]:
        """The adapter file's metadata plus :data:`ADAPTER_METADATA_KEY` (path, type, variant, rank, alpha)."""
        meta = dict(self._adapter.metadata())
        meta[ADAPTER_METADATA_KEY] = json.dumps({
            "path": str(self.path), "peft_type": self.config.peft_type, "variant": self.config.variant,
            "r": self.config.r, "lora_alpha": self.config.lora_alpha, "adapted": len(self.adapted_keys),
            "base_model_name_or_path": self.config.base_model_name_or_path,
        }, sort_keys=True)
        return meta

    def num_params(self) -> int:
        """Coordinates of the dense task vector (every floating tensor of the base)."""
        return sum(_numel(self._base.shape(k)) for k in self._keys)

    def adapter_params(self) -> int:
        """Entries stored in the adapter file."""
        return sum(_numel(self._adapter.shape(k)) for k in self._adapter.keys())

    def header_sha256(self) -> str:
        """sha256 over the adapter file's header hash and the config's bytes."""
        return _digest(self._adapter.header_sha256(), self._adapter_files.config.read_bytes())

    def fingerprint(self) -> str:
        """sha256 over the adapter file's fingerprint and the config's bytes."""
        return _digest(self._adapter.fingerprint(), self._adapter_files.config.read_bytes())

    # forming deltas --------------------------------------------------------------------------------
    def _fill(self, plan: Plan, target: torch.Tensor) -> None:
        """Write the delta of ``plan`` into ``target`` (float32, the base tensor's shape)."""
        if plan.a is not None and plan.b is not None:
            self._low_rank_into(plan.a, plan.b, plan.scale, plan.transpose, target)
        else:
            target.zero_()
        if plan.replace is not None or plan.magnitude is not None:
            base = self._base.get_tensor(plan.key).to(torch.float32)
            weight = self._read(plan.replace) if plan.replace is not None else base  # what the loaded layer holds
            if plan.magnitude is not None:
                torch.sub(self._dora(plan, weight + target), base, out=target)
            else:
                target.add_(weight - base)
        if plan.bias is not None:
            target.add_(self._read(plan.bias), alpha=plan.scale)

    def _low_rank_into(self, a_name: str, b_name: str, scale: float, transpose: bool, target: torch.Tensor) -> None:
        """target = B @ (scale * A) (transposed: (scale * A)^T @ B^T), formed in place (the scale goes on
        the small factor: one pass over the dense result)."""
        a, b = self._read(a_name), self._read(b_name)
        a2, b2 = a.reshape(a.shape[0], -1).mul_(scale), b.reshape(b.shape[0], -1)  # (r, in...), (out, r)
        if transpose:
            torch.matmul(a2.T, b2.T, out=target.view(a2.shape[1], b2.shape[0]))
        else:
            torch.matmul(b2, a2, out=target.view(b2.shape[0], a2.shape[1]))

    def _dora(self, plan: Plan, combined: torch.Tensor) -> torch.Tensor:
        """m / ||W + dW||_row * (W + dW), the norm over each output row (PEFT's DoRA merge)."""
        rows = combined.T if plan.transpose else combined  # (out, in)
        factor = self._read(str(plan.magnitude)) / torch.linalg.norm(rows, dim=1)
        merged = factor.view(-1, 1) * rows
        return (merged.T if plan.transpose else merged).contiguous()

    def _read(self, name: str) -> torch.Tensor:
        return self._adapter.get_tensor(name).to(torch.float32)

    def _require(self, key: str) -> None:
        if key not in self._known:
            raise KeyMismatchError(f"{self.path} (an adapter of {self._base.path}) has no floating tensor {key!r}",
                                   missing=[key])


def _numel(shape: tuple[int, ...]) -> int:
    n = 1
    for d in shape:
        n *= d
    return n


def _digest(first: str, config: bytes) -> str:
    h = hashlib.sha256()
    h.update(first.encode())
    h.update(hashlib.sha256(config).digest())
    return h.hexdigest()
