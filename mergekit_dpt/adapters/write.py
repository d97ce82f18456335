"""``save_lora``: a task vector written as a PEFT LoRA adapter folder (low-rank extraction).

Which tensor goes where (the documented rule):

- a 2-D ``<module>.weight`` whose module is not an embedding (its last name part holds ``embed``, or is
  ``wte``, ``wpe``, ``shared``): LoRA factors of its best rank-r approximation, B = U S^1/2,
  A = S^1/2 V^T, ``lora_alpha = r`` (s = 1); ranks that differ from the common one go to
  ``rank_pattern`` and ``alpha_pattern``;
- every other changed tensor (embeddings, norms, biases, conv kernels): the whole module goes to
  ``modules_to_save`` (its tensors written as base + delta in the base's dtype), unless the module is a
  LoRA target (a bias beside a LoRA'd weight) or holds tensors of sub-modules: then it is left out;
- tensors whose delta is zero are left out (the base already holds them).

The report gives each tensor's route and relative Frobenius error, and the total error over all
changed tensors (a tensor left out counts with error 1).
"""

from __future__ import annotations

import json
import os
import re
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch

from mergekit_dpt.adapters.config import CONFIG_NAME, WEIGHT_NAMES
from mergekit_dpt.adapters.lowrank import factorize
from mergekit_dpt.adapters.names import PREFIX
from mergekit_dpt.errors import OutputError, ParameterError

WEIGHTS = WEIGHT_NAMES[0]
LORA_KIND = "lora_adapter"
_EMBEDDING = re.compile(r"(embed|^wte$|^wpe$|^shared$)")


class VectorLike(Protocol):
    """What ``save_lora`` reads: a TaskVector, a merge result's task vector, or any mapping-like of deltas."""

    def keys(self) -> Iterable[str]: ...
    def shape(self, key: str) -> tuple[int, ...]: ...
    def __getitem__(self, key: str) -> torch.Tensor: ...


@dataclass(frozen=True)
class TensorRoute:
    """What became of one tensor: ``route`` is "lora", "modules_to_save", "left_out" or "unchanged"."""

    name: str
    shape: tuple[int, ...]
    route: str
    rank: int = 0
    error: float = 0.0  # ||delta - written||_F / ||delta||_F
    norm: float = 0.0  # ||delta||_F
    reason: str = ""


@dataclass(frozen=True)
class LoraReport:
    output: list[Path]
    tensors: list[TensorRoute] = field(default_factory=list)
    total_error: float = 0.0
    target_modules: list[str] = field(default_factory=list)
    modules_to_save: list[str] = field(default_factory=list)
    adapter_params: int = 0

    def routed(self, route: str) -> list[TensorRoute]:
        return [t for t in self.tensors if t.route == route]

    def to_json(self) -> dict[str, Any]:
        return {
            "output": [str(p) for p in self.output], "total_error": self.total_error,
            "target_modules": self.target_modules, "modules_to_save": self.modules_to_save,
            "adapter_params": self.adapter_params,
            "tensors": [{"name": t.name, "shape": list(t.shape), "route": t.route, "rank": t.rank,
                         "error": t.error, "norm": t.norm, "reason": t.reason} for t in self.tensors],
        }


def save_lora(
    vector: VectorLike,
    base: Any,
    path: str | os.PathLike[str],
    rank: int = 16,
    *,
    min_energy: float | None = None,
    overwrite: bool = False,
    metadata: Mapping[str, str] | None = None,
    seed: int = 0,
    protect: Iterable[str | os.PathLike[str]] = (),
    progress: Callable[[int, int], None] | None = None,
) -> LoraReport:
    """Write ``vector`` (deltas over ``base``, an opened checkpoint) as a PEFT LoRA folder at ``path``.

    ``rank``: the rank of every LoRA pair (the largest with ``min_energy``, which picks per tensor the
    smallest rank keeping that share of the squared singular values). One delta is read at a time; the
    adapter (LoRA factors and ``modules_to_save`` tensors) is assembled in memory and written at the end.
    Nothing is written on any error; an existing folder is replaced only when this toolkit wrote it
    (``overwrite`` moves another aside). ``protect``: inputs that must not be overwritten (the base's
    files are always protected).
    """
    _check_args(rank, min_energy)
    target = Path(os.fspath(path))
    _check_target(target, [*protect, *base.files], overwrite)
    keys = [k for k in sorted(vector.keys()) if k not in base.aliases]
    lora_modules = {k[: -len(".weight")] for k in keys if _lora_candidate(k, vector.shape(k))}
    tensors: dict[str, torch.Tensor] = {}
    routes: list[TensorRoute] = []
    ranks: dict[str, int] = {}
    saved_modules: set[str] = set()
    for i, key in enumerate(keys):
        delta = vector[key].to(torch.float32)
        routes.append(_route(key, delta, base, vector, lora_modules, rank, min_energy, seed, tensors, ranks,
                             saved_modules))
        if progress is not None:
            progress(i + 1, len(keys))
    config = lora_config(base, ranks, sorted(saved_modules))
    report = _report(routes, ranks, sorted(saved_modules), tensors)
    meta = _metadata(base, rank, min_energy, seed, report, metadata)
    files = _publish(target, tensors, config, meta, overwrite)
    return LoraReport(files, report.tensors, report.total_error, report.target_modules, report.modules_to_save,
                      report.adapter_params)


def _check_args(rank: int, min_energy: float | None) -> None:
    if not isinstance(rank, int) or isinstance(rank, bool) or rank < 1:
        raise ParameterError(f"--to-lora rank must be a positive integer, got {rank!r}")
    if min_energy is not None and not 0.0 < min_energy <= 1.0:
        raise ParameterError(f"--lora-min-energy must lie in (0, 1], got {min_energy!r}")


def _lora_candidate(key: str, shape: tuple[int, ...]) -> bool:
    if len(shape) != 2 or not key.endswith(".weight"):
        return False
    return _EMBEDDING.search(key[: -len(".weight")].rpartition(".")[2]) is None


def _route(key: str, delta: torch.Tensor, base: Any, vector: VectorLike, lora_modules: set[str], rank: int,
           min_energy: float | None, seed: int, tensors: dict[str, torch.Tensor], ranks: dict[str, int],
           saved_modules: set[str]) -> TensorRoute:
    shape = tuple(delta.shape)
    norm = float(torch.linalg.norm(delta.reshape(-1)))
    if norm == 0.0:
        return TensorRoute(key, shape, "unchanged")
    module = key.rpartition(".")[0]
    if module in lora_modules and key == f"{module}.weight":
        f = factorize(delta, rank, min_energy=min_energy, seed=seed, name=key)
        tensors[f"{PREFIX}{module}.lora_A.weight"] = f.a
        tensors[f"{PREFIX}{module}.lora_B.weight"] = f.b
        ranks[module] = f.rank
        return TensorRoute(key, shape, "lora", f.rank, f.error, norm)
    reason = _why_not_saved(module, base, lora_modules)
    if reason:
        return TensorRoute(key, shape, "left_out", 0, 1.0, norm, reason)
    if module not in saved_modules:
        saved_modules.add(module)
        for name in _module_keys(module, base):
            value = base.get_tensor(name)
            if name in vector.keys():
                value = (value.to(torch.float32) + vector[name].to(torch.float32)).to(value.dtype)
            tensors[f"{PREFIX}{name}"] = value
    stored = tensors[f"{PREFIX}{key}"].to(torch.float32) - base.get_tensor(key).to(torch.float32)
    return TensorRoute(key, shape, "modules_to_save", 0, float(torch.linalg.norm(stored - delta)) / norm, norm)


def _module_keys(module: str, base: Any) -> list[str]:
    return [k for k in base.keys() if k.startswith(module + ".")] if module else []


def _why_not_saved(module: str, base: Any, lora_modules: set[str]) -> str:
    if not module:
        return "a parameter outside any module (modules_to_save needs a module)"
    if module in lora_modules:
        return f"its module {module!r} is a LoRA target (PEFT cannot also save it whole)"
    names = _module_keys(module, base)
    if any("." in k[len(module) + 1:] for k in names):
        return f"its module {module!r} holds sub-modules (saving it whole would copy them)"
    if any(not base.dtype(k).is_floating_point for k in names):
        return f"its module {module!r} holds non-floating buffers"
    return ""


def lora_config(base: Any, ranks: Mapping[str, int], modules_to_save: list[str]) -> dict[str, Any]:
    """The ``adapter_config.json`` of the written folder: lora_alpha = r everywhere (s = 1)."""
    common = Counter(ranks.values()).most_common(1)[0][0] if ranks else 1
    pattern = {m: r for m, r in sorted(ranks.items()) if r != common}
    return {
        "peft_type": "LORA", "base_model_name_or_path": str(base.path), "task_type": None,
        "r": common, "lora_alpha": common, "rank_pattern": pattern, "alpha_pattern": dict(pattern),
        "target_modules": sorted(ranks), "modules_to_save": modules_to_save or None,
        "bias": "none", "fan_in_fan_out": False, "use_rslora": False, "use_dora": False, "lora_dropout": 0.0,
        "init_lora_weights": True, "inference_mode": True,
    }


def _report(routes: list[TensorRoute], ranks: Mapping[str, int], saved: list[str],
            tensors: Mapping[str, torch.Tensor]) -> LoraReport:
    total_sq = sum(t.norm**2 for t in routes)
    residual_sq = sum((t.error * t.norm) ** 2 for t in routes)
    total = (residual_sq / total_sq) ** 0.5 if total_sq > 0 else 0.0
    return LoraReport([], routes, total, sorted(ranks), saved, sum(t.numel() for t in tensors.values()))


def _metadata(base: Any, rank: int, min_energy: float | None, seed: int, report: LoraReport,
              extra: Mapping[str, str] | None) -> dict[str, str]:
    """``extra`` plus the provenance record: a record already in ``extra`` (a merge's) gains a ``lora``
    entry; otherwise a new ``lora_adapter`` record."""
    from mergekit_dpt.provenance import METADATA_KEY, base_identity, provenance, read_provenance

    meta = dict(extra or {})
    fields: dict[str, Any] = {"base": base_identity(base), "rank": rank, "min_energy": min_energy, "seed": seed,
                              "total_error": report.total_error,
                              "left_out": [t.name for t in report.routed("left_out")]}
    existing = read_provenance(meta)
    if existing is not None:
        meta[METADATA_KEY] = json.dumps({**existing, "lora": fields}, sort_keys=True, default=str)
    else:
        meta.update(provenance(LORA_KIND, **fields))
    return meta


def _check_target(target: Path, protect: list[Any], overwrite: bool) -> None:
    from mergekit_dpt.io import atomic

    if target.name.lower().endswith((".safetensors", ".bin", ".pt", ".pth", ".ckpt", ".json")):
        raise OutputError(f"{target}: a PEFT adapter is a folder; give a folder path (e.g. adapter/) for --output")
    atomic.check_protected(target, protect, folder=True)
    foreign = atomic.check_replaceable(target, folder=True)
    if foreign is not None and not overwrite:
        raise atomic.refuse_foreign(target, foreign)


def _publish(target: Path, tensors: Mapping[str, torch.Tensor], config: Mapping[str, Any],
             meta: dict[str, str], overwrite: bool) -> list[Path]:
    """Write both files into a temp folder beside ``target`` and rename it into place (nothing on failure)."""
    from mergekit_dpt.io import atomic, ownership

    if not tensors:
        raise ParameterError(f"nothing to write to {target}: every tensor of the task vector is zero")
    names = [CONFIG_NAME, WEIGHTS]
    meta.update(ownership.stamp(names))
    created = atomic.make_parents(target.parent)
    temp = atomic.temp_sibling(target)
    lock = -1
    try:
        temp.mkdir()
        lock = atomic.lock(temp)
        _write_safetensors(temp / WEIGHTS, tensors, meta)
        _write_durable(temp / CONFIG_NAME, (json.dumps(config, indent=2, sort_keys=True) + "\n").encode())
        atomic.fsync_dir(temp)
        foreign = atomic.check_replaceable(target, folder=True)
        if foreign is not None:
            if not overwrite:
                raise atomic.refuse_foreign(target, foreign)
            atomic.move_aside(target)
        atomic.publish_folder(temp, target)
    except BaseException as exc:
        atomic.discard(temp)
        atomic.remove_empty_dirs(created)
        if isinstance(exc, OSError) and not isinstance(exc, OutputError):
            raise OutputError(f"cannot write {target}: {exc}") from exc
        raise
    finally:
        if lock >= 0:
            os.close(lock)
    return [target / name for name in names]


def _write_safetensors(path: Path, tensors: Mapping[str, torch.Tensor], meta: Mapping[str, str]) -> None:
    """One safetensors file, byte-deterministic: header keys sorted, tensors in name order, fsynced."""
    from mergekit_dpt.io.info import DTYPE_CODES
    from mergekit_dpt.io.rawio import byte_view, require_little_endian

    require_little_endian(OutputError)
    names = sorted(tensors)
    header: dict[str, Any] = {"__metadata__": dict(sorted(meta.items()))}
    offset = 0
    for name in names:
        t = tensors[name]
        size = t.numel() * t.element_size()
        header[name] = {"dtype": DTYPE_CODES[t.dtype], "shape": list(t.shape), "data_offsets": [offset, offset + size]}
        offset += size
    raw = json.dumps(header, separators=(",", ":"), sort_keys=True).encode("utf-8")
    raw += b" " * (-len(raw) % 8)  # the data starts 8-byte aligned, as safetensors writes it
    with open(path, "xb") as f:
        f.write(len(raw).to_bytes(8, "little"))
        f.write(raw)
        for name in names:
            f.write(byte_view(tensors[name].detach().contiguous()))
        f.flush()
        os.fsync(f.fileno())


def _write_durable(path: Path, data: bytes) -> None:
    with open(path, "xb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
