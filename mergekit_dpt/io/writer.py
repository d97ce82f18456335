"""Streaming, atomic safetensors output: :class:`CheckpointWriter` and :func:`save_file`.

Every tensor's name, dtype and shape is known before the first byte is written, so the whole layout
is planned up front (shards, offsets, a generously reserved header); tensors are then written at
their offsets with ``os.pwrite`` in any order, one in memory at a time, and the header goes into its
reserved room at commit. Output goes to temp names and is renamed into place only when complete.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from types import TracebackType

import torch

from mergekit_dpt.errors import OutputError, ParameterError, format_names
from mergekit_dpt.io import atomic, ownership
from mergekit_dpt.io.info import TensorInfo
from mergekit_dpt.io.locate import SAFE_INDEX, WEIGHT_SUFFIXES
from mergekit_dpt.io.plan import assign_shards, shard_names
from mergekit_dpt.io.rawio import byte_view, require_little_endian
from mergekit_dpt.io.shardfile import ShardFile
from mergekit_dpt.io.sidefiles import check_copy_files, check_extra_files, copy_durable, write_durable
from mergekit_dpt.io.sizes import format_size, parse_size


class CheckpointWriter:
    """Write the tensors described by ``specs`` to ``path`` as safetensors, atomically.

    ``path`` ending in ``.safetensors`` gives one file (refused if ``max_shard_size`` would need
    shards); any other path gives a Hugging Face folder: ``model.safetensors``, or
    ``model-0000i-of-0000N.safetensors`` + ``model.safetensors.index.json``, plus ``copy_files``.
    Every shard carries ``metadata``. Use it as a context manager: leaving the block normally
    commits (every spec must have been written), any exception - KeyboardInterrupt included -
    aborts and removes every temp file, leaving an old target untouched. A target that is, lies in,
    or (for a folder) contains a ``protect`` path is refused before anything is written, and so is an
    existing target that this toolkit did not write (see :mod:`mergekit_dpt.io.ownership`) unless
    ``overwrite``: it is then moved aside to ``<name>.replaced-<time>`` (``replaced``), never deleted.
    Temp files that killed runs left beside the target are removed first (with a warning).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        specs: Sequence[TensorInfo],
        metadata: Mapping[str, str] | None = None,
        *,
        max_shard_size: int | str | None = None,
        protect: Iterable[str | os.PathLike[str]] = (),
        copy_files: Iterable[str | os.PathLike[str]] = (),
        overwrite: bool = False,
        extra_files: Mapping[str, bytes] | None = None,
    ) -> None:
        require_little_endian(OutputError)
        self.path = Path(os.fspath(path))
        self._folder = not self.path.name.lower().endswith(".safetensors")
        _check_suffix(self.path)
        self._specs = _check_specs(specs, self.path)
        self._metadata = _check_metadata(metadata or {})
        limit = None if max_shard_size is None else parse_size(max_shard_size)
        self._groups = assign_shards(list(self._specs.values()), limit)
        self._copy = check_copy_files(copy_files, self._folder, self.path)
        self._extra = check_extra_files(extra_files or {}, self._copy, self._folder, self.path)
        self._protect = tuple(protect)
        self._overwrite = overwrite
        self._metadata.update(ownership.stamp(self._output_names()))
        total = sum(i.nbytes for i in self._specs.values())
        if not self._folder and limit is not None and total > limit:
            raise OutputError(
                f"cannot write {self.path} as one file: its {format_size(total)} exceed max_shard_size "
                f"{format_size(limit or 0)}; pass a folder path (not ending in .safetensors) to write shards"
            )
        self._check_target()
        self._state = "new"
        self._temp: Path | None = None
        self._created: list[Path] = []
        self._shards: list[ShardFile] = []
        self._shard_of: dict[str, ShardFile] = {}
        self._written: set[str] = set()
        self._parts: dict[str, int] = {}  # elements written so far of tensors written in parts
        self._lock = -1
        self.files: list[Path] = []  # the final paths, filled in by a successful commit
        self.replaced: Path | None = None  # where a foreign old target was moved (overwrite only)

    def _output_names(self) -> list[str] | None:
        if not self._folder:
            return None
        names = shard_names(len(self._groups))
        return [*names, *([SAFE_INDEX] if len(names) > 1 else []), *(p.name for p in self._copy), *self._extra]

    def _check_target(self) -> str | None:
        """Refuse a protected or foreign target; returns why it is foreign when ``overwrite`` allows it."""
        atomic.check_protected(self.path, self._protect, folder=self._folder)
        foreign = atomic.check_replaceable(self.path, folder=self._folder)
        if foreign is not None and not self._overwrite:
            raise atomic.refuse_foreign(self.path, foreign)
        return foreign

    def __enter__(self) -> CheckpointWriter:
        self._open()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()

    def _open(self) -> None:
        if self._state != "new":
            raise OutputError(f"the writer for {self.path} was already used; create a new one")
        self._state = "open"
        try:
            self._created = atomic.make_parents(self.path.parent)
            _warn_stale(self.path, atomic.remove_stale(self.path))
            self._temp = atomic.temp_sibling(self.path)
            if self._folder:
                self._temp.mkdir()
                self._lock = atomic.lock(self._temp)
                paths = [self._temp / name for name in shard_names(len(self._groups))]
            else:
                paths = [self._temp]
            for shard_path, infos in zip(paths, self._groups):
                shard = ShardFile(shard_path, infos, self._metadata)
                self._shards.append(shard)
                self._shard_of.update(dict.fromkeys((i.name for i in infos), shard))
            if not self._folder:
                self._lock = atomic.lock(self._temp)
        except BaseException as exc:
            self.abort()
            if isinstance(exc, OSError) and not isinstance(exc, OutputError):
                raise OutputError(f"cannot create {self.path}: {exc}") from exc
            raise

    def write(self, name: str, tensor: torch.Tensor) -> None:
        """Write one tensor; its dtype and shape must match its spec. Any order; each name once."""
        self._require_open()
        info = self._specs.get(name)
        if info is None:
            raise ParameterError(f"{self.path}: tensor {name!r} is not among the writer's specs")
        if name in self._written:
            raise ParameterError(f"{self.path}: tensor {name!r} was already written")
        if isinstance(tensor, torch.Tensor) and (tensor.dtype != info.dtype or tuple(tensor.shape) != info.shape):
            raise ParameterError(
                f"{self.path}: tensor {name!r} has dtype {tensor.dtype} and shape {list(tensor.shape)}, "
                f"but its spec says {info.dtype} and {list(info.shape)}"
            )
        data = cpu_contiguous(tensor, name)
        try:
            self._shard_of[name].write(name, byte_view(data))
        except OSError as exc:
            raise _write_error(self.path, exc, f" (tensor {name!r})") from exc
        self._written.add(name)

    def write_part(self, name: str, flat: torch.Tensor, start: int) -> None:
        """Write elements ``[start, start + flat.numel())`` of tensor ``name`` (flat, its dtype).

        A tensor may arrive in disjoint parts, in any order; it counts as written once its parts
        cover every element (:meth:`commit` refuses a tensor left incomplete).
        """
        self._require_open()
        info = self._specs.get(name)
        if info is None:
            raise ParameterError(f"{self.path}: tensor {name!r} is not among the writer's specs")
        done = self._parts.get(name, 0)
        if name in self._written or flat.dim() != 1 or flat.dtype != info.dtype or not (
                start >= 0 and start + flat.numel() <= info.numel and done + flat.numel() <= info.numel):
            raise ParameterError(
                f"{self.path}: part [{start}, {start + flat.numel()}) of tensor {name!r} ({flat.dtype}, "
                f"{flat.dim()}-D) does not fit its spec ({info.dtype}, {info.numel} elements, {done} written)"
            )
        data = cpu_contiguous(flat, name)
        try:
            self._shard_of[name].write(name, byte_view(data), start * info.dtype.itemsize)
        except OSError as exc:
            raise _write_error(self.path, exc, f" (tensor {name!r})") from exc
        self._parts[name] = done + flat.numel()
        if self._parts[name] == info.numel:
            self._written.add(name)

    def patch(self, name: str, positions: torch.Tensor, values: torch.Tensor) -> None:
        """Overwrite single elements of a written tensor: flat ``positions`` get ``values`` (its dtype)."""
        self._require_open()
        info = self._specs.get(name)
        if info is None or name not in self._written:
            raise ParameterError(f"{self.path}: tensor {name!r} must be written before it is patched")
        if values.dtype != info.dtype or positions.numel() != values.numel() or (
                positions.numel() and not 0 <= int(positions.min()) <= int(positions.max()) < info.numel):
            raise ParameterError(f"{self.path}: a patch of tensor {name!r} does not fit its spec")
        flat = cpu_contiguous(values.reshape(-1), name)
        if positions.numel() == 0:
            return
        order = torch.argsort(positions.reshape(-1))
        where, flat = positions.reshape(-1)[order], flat[order]
        try:
            if int(where[-1]) - int(where[0]) + 1 == where.numel():  # one run: one write
                self._shard_of[name].write(name, byte_view(flat.contiguous()), int(where[0]) * info.dtype.itemsize)
            else:
                self._shard_of[name].scatter(name, where, flat)
        except OSError as exc:
            raise _write_error(self.path, exc, f" (tensor {name!r})") from exc

    def update_metadata(self, metadata: Mapping[str, str]) -> None:
        """Add or replace metadata entries; allowed until commit."""
        if self._state not in ("new", "open"):
            raise OutputError(f"the writer for {self.path} is {self._state}; metadata can no longer change")
        self._metadata.update(_check_metadata(metadata))

    def commit(self) -> list[Path]:
        """Finish every file, fsync, rename into place; returns the final paths. Aborts on failure."""
        self._require_open()
        missing = [name for name in self._specs if name not in self._written]
        try:
            if missing:
                raise OutputError(
                    f"{self.path} was not written: {len(missing)} tensor(s) were never written: {format_names(missing)}"
                )
            for shard in self._shards:
                shard.finish(self._metadata)
            foreign = self._check_target()  # the target may have changed while we wrote
            self.files = self._publish(foreign is not None)
            self._release()
        except BaseException as exc:
            self.abort()
            if isinstance(exc, OSError) and not isinstance(exc, OutputError):
                raise _write_error(self.path, exc) from exc
            raise
        self._state = "committed"
        return self.files

    def _publish(self, foreign: bool) -> list[Path]:
        if self._temp is None:  # pragma: no cover - _open always sets it
            raise OutputError(f"the writer for {self.path} was never opened")
        if foreign:  # --overwrite of something we did not write: keep it, under another name
            self.replaced = atomic.move_aside(self.path)
            warnings.warn(f"{self.path} was not written by mergekit_dpt; --overwrite moved it to {self.replaced}",
                          stacklevel=4)
        if not self._folder:
            atomic.publish_file(self._temp, self.path)
            return [self.path]
        names = [s.path.name for s in self._shards]
        if len(names) > 1:
            write_durable(self._temp / SAFE_INDEX, _index_json(self._shards))
            names.append(SAFE_INDEX)
        for source in self._copy:
            copy_durable(source, self._temp / source.name)
            names.append(source.name)
        for name, data in self._extra.items():
            write_durable(self._temp / name, data)
            names.append(name)
        atomic.fsync_dir(self._temp)
        atomic.publish_folder(self._temp, self.path)
        return [self.path / name for name in names]

    def abort(self) -> None:
        """Close and remove every temp file; nothing appears at the target. Safe to call twice."""
        for shard in self._shards:
            shard.close()
        self._release()
        if self._temp is not None:
            atomic.discard(self._temp)
        atomic.remove_empty_dirs(self._created)
        self._created = []
        self._state = "aborted"

    def _release(self) -> None:
        if self._lock >= 0:
            os.close(self._lock)
            self._lock = -1

    def _require_open(self) -> None:
        if self._state != "open":
            hint = "use `with CheckpointWriter(...) as writer:`" if self._state == "new" else "create a new one"
            raise OutputError(f"the writer for {self.path} is {self._state}; {hint}")


def _check_suffix(path: Path) -> None:
    """A name ending like a weight file we do not write (``out.pt``) is a mistake, not a folder name."""
    name = path.name.lower()
    if name.endswith(WEIGHT_SUFFIXES) and not name.endswith(".safetensors"):
        raise OutputError(
            f"cannot write {path}: mergekit_dpt writes safetensors only; give a path ending in .safetensors "
            f"for one file, or a folder name without a weight-file suffix"
        )


def _warn_stale(target: Path, removed: Sequence[Path]) -> None:
    if removed:
        warnings.warn(f"removed {len(removed)} temporary file(s) that an interrupted run left beside {target}: "
                      f"{format_names([p.name for p in removed])}", stacklevel=4)


def _write_error(path: Path, exc: OSError, where: str = "") -> OutputError:
    reason = exc.strerror or str(exc)
    return OutputError(f"cannot write {path}{where}: {reason}; nothing was written (free space or choose another path)")


def _check_specs(specs: Sequence[TensorInfo], path: Path) -> dict[str, TensorInfo]:
    result: dict[str, TensorInfo] = {}
    for spec in specs:
        if not isinstance(spec, TensorInfo):
            raise ParameterError(f"{path}: writer specs must be TensorInfo, got {type(spec).__name__}")
        if spec.name in result:
            raise ParameterError(f"{path}: tensor {spec.name!r} appears twice in the writer's specs")
        if not isinstance(spec.name, str) or not spec.name or spec.name == "__metadata__":
            raise ParameterError(f"{path}: invalid tensor name {spec.name!r}")
        result[spec.name] = spec
    if not result:
        raise OutputError(f"refusing to write {path}: there are no tensors to write")
    return dict(sorted(result.items()))


def _check_metadata(metadata: Mapping[str, str]) -> dict[str, str]:
    if not isinstance(metadata, Mapping) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in metadata.items()
    ):
        raise ParameterError("safetensors metadata must map strings to strings; json.dumps other values")
    return dict(metadata)


def _index_json(shards: Sequence[ShardFile]) -> bytes:
    weight_map = {name: s.path.name for s in shards for name in s.entries}
    document = {
        "metadata": {"total_size": sum(s.data_len for s in shards)},
        "weight_map": dict(sorted(weight_map.items())),
    }
    return (json.dumps(document, indent=2) + "\n").encode("utf-8")


def cpu_contiguous(tensor: object, name: str) -> torch.Tensor:
    """``tensor`` detached, on the CPU and contiguous, or a ParameterError saying what to do."""
    if not isinstance(tensor, torch.Tensor):
        raise ParameterError(f"{name!r} is a {type(tensor).__name__}, not a torch.Tensor; use torch.as_tensor")
    if tensor.layout != torch.strided:
        raise ParameterError(f"tensor {name!r} is sparse; call .to_dense() first")
    if tensor.is_quantized:
        raise ParameterError(f"tensor {name!r} is quantized; call .dequantize() first")
    if tensor.device.type == "meta":
        raise ParameterError(f"tensor {name!r} is on the meta device and holds no data")
    return tensor.detach().to("cpu").contiguous()


def save_file(
    tensors: Mapping[str, torch.Tensor],
    path: str | os.PathLike[str],
    metadata: Mapping[str, str] | None = None,
    *,
    max_shard_size: int | str | None = None,
    protect: Iterable[str | os.PathLike[str]] = (),
    copy_files: Iterable[str | os.PathLike[str]] = (),
    overwrite: bool = False,
) -> list[Path]:
    """Write an in-memory ``{name: tensor}`` dict as safetensors (see :class:`CheckpointWriter`).

    The caller's dict and tensors are never modified; tensors are moved to the CPU and made
    contiguous one at a time. Tensors sharing memory are written as independent copies. Returns
    the paths written.
    """
    if not isinstance(tensors, Mapping):
        raise ParameterError(f"save_file needs a mapping of name -> tensor, got {type(tensors).__name__}")
    specs = []
    for name, tensor in tensors.items():
        if not isinstance(tensor, torch.Tensor):
            raise ParameterError(f"{name!r} is a {type(tensor).__name__}, not a torch.Tensor; use torch.as_tensor")
        specs.append(TensorInfo.of(name, tensor))
    writer = CheckpointWriter(
        path, specs, metadata, max_shard_size=max_shard_size, protect=protect, copy_files=copy_files,
        overwrite=overwrite,
    )
    with writer:
        for name in sorted(tensors):
            writer.write(name, tensors[name])
    return writer.files
