"""Materials of an FSDP-sharded run, read one tensor at a time, and the streamed writing of them.

Under ``sharding="fsdp"`` no rank holds a whole material, mask or Theta_0: :class:`ShardedTensors`
is a read-only mapping over local shards whose ``[name]`` gathers that one tensor (a collective:
every rank must read the same names in the same order; a world of one gathers nothing).
:func:`write_streamed` writes such a mapping as a checkpoint without ever holding more than one
gathered tensor: every rank gathers the tensors in the file's order, rank 0 writes each into a
:class:`~mergekit_dpt.io.CheckpointWriter` and drops it, so the file is byte for byte what
``save_file`` writes from the whole dict in one process.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import torch
import torch.distributed as dist

from mergekit_dpt.dpt.sharding import gather_full, local
from mergekit_dpt.io.info import TensorInfo


class ShardedTensors(Mapping[str, torch.Tensor]):
    """``name -> tensor`` over local shards (see the module docstring).

    ``shards[name]``: this rank's part of the tensor (or a DTensor, or a whole tensor that is not
    sharded); ``like[name]``: the sharded parameter whose layout ``shards[name]`` has (omit it for
    DTensors and whole tensors). :meth:`info` answers shape and dtype without gathering.
    """

    def __init__(self, shards: Mapping[str, torch.Tensor], like: Mapping[str, torch.Tensor] | None = None) -> None:
        self.shards = dict(shards)
        self.like = dict(like or {})

    def __getitem__(self, name: str) -> torch.Tensor:
        shard = self.shards[name]
        return gather_full(shard.detach(), self.like.get(name, shard))

    def __iter__(self) -> Iterator[str]:
        return iter(self.shards)

    def __len__(self) -> int:
        return len(self.shards)

    def info(self, name: str) -> TensorInfo:
        shard = self.shards[name]
        shape = self.like[name].shape if name in self.like else shard.shape
        return TensorInfo(name, tuple(shape), shard.dtype)

    def local(self, name: str) -> torch.Tensor:
        """This rank's part of ``name`` (no collective)."""
        return local(self.shards[name])

    def counts(self) -> dict[str, int]:
        """Nonzero entries per whole tensor: local counts summed over the ranks (one collective; a
        tensor held whole on every rank counts once)."""
        names = list(self.shards)
        main = not (dist.is_available() and dist.is_initialized()) or dist.get_rank() == 0
        here = [int(torch.count_nonzero(self.local(n))) if main or self._is_part(n) else 0 for n in names]
        if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
            return dict(zip(names, _summed(here, next(iter(self.shards.values()), None))))
        return dict(zip(names, here))

    def _is_part(self, name: str) -> bool:
        """Whether this rank holds a part of ``name`` (a shard), not all of it."""
        return getattr(self.like.get(name, self.shards[name]), "device_mesh", None) is not None


def infos_of(tensors: Mapping[str, torch.Tensor], names: Sequence[str] | None = None) -> list[TensorInfo]:
    """The specs of ``names`` (default: all, in order); mappings with an ``info`` method answer without gathering."""
    info = getattr(tensors, "info", None)
    out = []
    for name in tensors if names is None else names:
        if callable(info):
            out.append(info(name))
        else:
            value = tensors[name]
            out.append(TensorInfo(name, tuple(value.shape), value.dtype))
    return out


def count_true(tensors: Mapping[str, torch.Tensor]) -> dict[str, int]:
    """Nonzero entries per tensor; mappings with a ``counts`` method answer without gathering."""
    counts = getattr(tensors, "counts", None)
    if callable(counts):
        return dict(counts())
    return {name: int(torch.count_nonzero(tensors[name])) for name in tensors}


def _summed(values: Sequence[int], like: torch.Tensor | None) -> list[int]:
    """``values`` summed over the ranks (one all-reduce, on the collectives' device)."""
    from mergekit_dpt.dpt.distributed import comm_device

    device = comm_device(local(like).device if like is not None else torch.device("cpu"))
    total = torch.tensor(list(values), dtype=torch.int64, device=device)
    dist.all_reduce(total)
    return [int(v) for v in total.tolist()]


def write_streamed(path: str | os.PathLike[str], tensors: Mapping[str, torch.Tensor],
                   metadata: Mapping[str, str], *, main: bool) -> Path:
    """Write ``tensors`` at ``path`` one tensor at a time (``main``: this rank writes; the others only
    take part in the gathers). The bytes are those of ``save_file(dict(tensors), path, metadata)``."""
    from mergekit_dpt.io import CheckpointWriter

    names = sorted(tensors)  # save_file's order of writing
    if not main:
        for name in names:
            tensors[name]  # the gather, in the writer's order
        return Path(path)
    with CheckpointWriter(path, infos_of(tensors), metadata) as writer:
        for name in names:
            writer.write(name, tensors[name])
    return Path(path)
