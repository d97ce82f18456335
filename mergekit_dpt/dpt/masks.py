"""Task masks: bool masks over the DPT scope, masked updates, and mask files.

Mask file format (``dptmerge merge --mask TASK=FILE`` reads it)
----------------------------------------------------------------
A safetensors file of **bool** tensors named by the model's ``state_dict`` keys and shaped like the
parameters (a tied weight appears under each of its names); ``True`` marks a coordinate the task
contributes to a merge. It holds one tensor per parameter of the DPT scope (the task's mask M_t
there), plus one per out-of-scope parameter the task's copy changed, marking the changed coordinates
(under the ``own`` policy: the task's own head; under ``shared``: the shared parameters, in the first
task's file only; under ``freeze``: none). A parameter without an entry contributes nothing: the
metadata says ``complete=True``. The provenance record (``mergekit_dpt.provenance``) has
``kind="mask"``, ``task``, ``complete=True``, ``scope`` (the scope description), ``scope_size``,
``budget`` (the task's allocation in coordinates), ``scope_count`` (coordinates of M_t: the budget),
``outside`` (the out-of-scope parameters included), ``count`` (coordinates set in the file) and ``run``
(the run record). Read one with :func:`load_mask_file`.

Masked updates
--------------
:class:`MaskedParams` confines an optimiser step to a mask, bit for bit, whatever the optimiser: the
gradient is zeroed outside the mask before the step, and after it every coordinate outside the mask is
reset to its anchor value (Theta_0), so momentum, Adam moments and weight decay cannot move it. Both are
integer bit operations on the float bits (``grad & inside``, ``anchor ^ ((p ^ anchor) & inside)``),
which are exact (signed zeros, NaN payloads) and several times faster on CPU than ``torch.where``.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence

import torch

from mergekit_dpt.dpt.sharding import local
from mergekit_dpt.errors import ParameterError

_INT_OF = {
    torch.float64: torch.int64,
    torch.float32: torch.int32,
    torch.float16: torch.int16,
    torch.bfloat16: torch.int16,
}


def bits(t: torch.Tensor) -> torch.Tensor:
    """The float tensor ``t`` viewed as integers of the same width (shares memory)."""
    return t.view(_INT_OF[t.dtype])


class MaskSet:
    """Each task's bool mask over the scope, their union (assigned coordinates) and per-tensor counts.

    Sharded (FSDP), ``shapes`` are the local shards' and ``scope_size`` the whole scope's: ``counts``
    are then local, while :meth:`size`, ``assigned_total`` and ``scope_size`` are global (kept from
    the global counts that :meth:`add` is given).
    """

    def __init__(self, tasks: Sequence[str], shapes: Mapping[str, torch.Size], device: torch.device,
                 scope_size: int | None = None) -> None:
        self.tasks = tuple(tasks)
        self.names = tuple(shapes)
        self.numel = {n: int(torch.Size(s).numel()) for n, s in shapes.items()}
        self.masks = {t: {n: torch.zeros(s, dtype=torch.bool, device=device) for n, s in shapes.items()} for t in tasks}
        self.assigned = {n: torch.zeros(s, dtype=torch.bool, device=device) for n, s in shapes.items()}
        self.counts = {t: dict.fromkeys(self.names, 0) for t in tasks}
        self.totals = dict.fromkeys(self.tasks, 0)
        self.assigned_total = 0
        self._scope_size = sum(self.numel.values()) if scope_size is None else scope_size

    @property
    def scope_size(self) -> int:
        return self._scope_size

    def size(self, task: str) -> int:
        return self.totals[task]

    def unassigned_total(self) -> int:
        return self.scope_size - self.assigned_total

    def owned_by_others_total(self, task: str) -> int:
        """Coordinates some other task owns and ``task`` does not (masks of ``task`` are assigned)."""
        return self.assigned_total - self.size(task)

    def add(self, task: str, index: Mapping[str, torch.Tensor], *, fresh: bool, total: int | None = None) -> None:
        """Give ``task`` the flat coordinates ``index``; ``fresh`` says they were unassigned; ``total``:
        how many were given over all shards (default: those of ``index``)."""
        for name, idx in index.items():
            self.masks[task][name].view(-1)[idx] = True
            self.counts[task][name] += idx.numel()
            if fresh:
                self.assigned[name].view(-1)[idx] = True
        given = sum(idx.numel() for idx in index.values()) if total is None else total
        self.totals[task] += given
        if fresh:
            self.assigned_total += given

    def unassigned(self) -> UnassignedPool:
        return UnassignedPool(self.assigned)

    def owned_by_others(self, task: str) -> OthersPool:
        return OthersPool(self.assigned, self.masks[task])

    def load(self, masks: Mapping[str, Mapping[str, torch.Tensor]]) -> None:
        """Replace every mask (from a saved state) and recount."""
        for task in self.tasks:
            for name in self.names:
                self.masks[task][name].copy_(masks[task][name])
                self.counts[task][name] = int(torch.count_nonzero(self.masks[task][name]))
        for name in self.names:
            union = self.assigned[name]
            union.zero_()
            for task in self.tasks:
                union |= self.masks[task][name]
        self.assigned_total = sum(int(torch.count_nonzero(a)) for a in self.assigned.values())
        self.totals = {t: sum(self.counts[t].values()) for t in self.tasks}

    def cpu(self, task: str) -> dict[str, torch.Tensor]:
        return {n: m.detach().cpu().clone() for n, m in self.masks[task].items()}


class UnassignedPool:
    """Coordinates no task owns yet."""

    def __init__(self, assigned: Mapping[str, torch.Tensor]) -> None:
        self._assigned = assigned

    def full(self, name: str) -> torch.Tensor:
        return ~self._assigned[name]

    def at(self, name: str, index: torch.Tensor) -> torch.Tensor:
        return ~self._assigned[name].view(-1)[index]


class OthersPool:
    """Coordinates another task owns and this one does not (forced overlap)."""

    def __init__(self, assigned: Mapping[str, torch.Tensor], mine: Mapping[str, torch.Tensor]) -> None:
        self._assigned, self._mine = assigned, mine

    def full(self, name: str) -> torch.Tensor:
        return self._assigned[name] & ~self._mine[name]

    def at(self, name: str, index: torch.Tensor) -> torch.Tensor:
        return self._assigned[name].view(-1)[index] & ~self._mine[name].view(-1)[index]


class MaskedParams:
    """Confine optimiser steps on ``params`` to ``masks`` (bit-exact; see the module docstring).

    ``counts[name]`` must hold the number of True entries of ``masks[name]`` (kept current by the
    caller); full and empty masks take shortcuts. Sharded parameters (DTensors) are confined on
    their local shards, which ``anchors``, ``masks`` and ``counts`` then describe.
    """

    def __init__(
        self,
        params: Mapping[str, torch.nn.Parameter],
        anchors: Mapping[str, torch.Tensor],
        masks: Mapping[str, torch.Tensor],
        counts: Mapping[str, int],
    ) -> None:
        self.params, self.anchors, self.masks, self.counts = params, anchors, masks, counts
        self._scratch: dict[tuple[torch.dtype, torch.device], torch.Tensor] = {}

    def _buffer(self, dtype: torch.dtype, like: torch.Tensor) -> torch.Tensor:
        key = (dtype, like.device)
        buf = self._scratch.get(key)
        if buf is None or buf.numel() < like.numel():
            biggest = max(local(p).numel() for p in self.params.values())
            buf = self._scratch[key] = torch.empty(biggest, dtype=dtype, device=like.device)
        return buf[: like.numel()].view(like.shape)

    def _inside(self, name: str, like: torch.Tensor) -> torch.Tensor:
        """0 / -1 (all bits set) int8 mask: -1 where the coordinate may change."""
        out = self._buffer(torch.int8, like)
        return torch.neg(self.masks[name].view(torch.int8), out=out)

    def mask_gradients(self) -> None:
        """Zero every gradient outside its mask (parameters without a gradient are left alone)."""
        for name, param in self.params.items():
            grad = None if param.grad is None else local(param.grad)
            count = self.counts[name]
            if grad is None or count == grad.numel():
                continue
            if count == 0:
                grad.zero_()
            else:
                bits(grad).bitwise_and_(self._inside(name, grad))

    @torch.no_grad()
    def restore(self) -> None:
        """Reset every coordinate outside its mask to the anchor, bit for bit."""
        for name, param in self.params.items():
            data, anchor = local(param.detach()), self.anchors[name]
            count = self.counts[name]
            if count == data.numel():
                continue
            if count == 0:
                data.copy_(anchor)
                continue
            pb, ab = bits(data), bits(anchor)
            tmp = self._buffer(pb.dtype, pb)
            torch.bitwise_xor(pb, ab, out=tmp)
            tmp.bitwise_and_(self._inside(name, pb))
            torch.bitwise_xor(tmp, ab, out=pb)


def reset_optimizer_state(optimizer: torch.optim.Optimizer, param: torch.Tensor, index: torch.Tensor) -> None:
    """Zero the per-coordinate optimiser state (tensors shaped like ``param``) at flat ``index``.

    Called when coordinates join a mask, so that state accumulated while they were outside it (for
    example from L2 weight decay inside Adam) cannot leak into their first updates.
    """
    state = optimizer.state.get(param)
    if not state:
        return
    for value in state.values():
        if isinstance(value, torch.Tensor) and value.shape == param.shape and value.is_floating_point():
            local(value).view(-1)[index] = 0  # sharded: ``index`` is into the local shard


def union(masks: Iterable[Mapping[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Coordinate-wise OR of several masks (names missing from a mask count as all False)."""
    out: dict[str, torch.Tensor] = {}
    for mask in masks:
        for name, m in mask.items():
            if m.dtype != torch.bool:
                raise ParameterError(f"mask {name!r} has dtype {m.dtype}; masks are bool tensors")
            out[name] = out[name] | m if name in out else m.clone()
    return out


def pack_bits(mask: torch.Tensor) -> torch.Tensor:
    """A bool mask as uint8 bytes, 8 coordinates per byte (big-endian bit order, zero padded)."""
    flat = mask.reshape(-1).to(torch.uint8)
    pad = (-flat.numel()) % 8
    if pad:
        flat = torch.cat([flat, flat.new_zeros(pad)])
    weights = torch.tensor([128, 64, 32, 16, 8, 4, 2, 1], dtype=torch.uint8, device=flat.device)
    return (flat.view(-1, 8) * weights).sum(dim=1, dtype=torch.uint8)


def unpack_bits(packed: torch.Tensor, shape: Sequence[int]) -> torch.Tensor:
    """Inverse of :func:`pack_bits`."""
    n = int(torch.Size(shape).numel())
    shifts = torch.arange(7, -1, -1, dtype=torch.uint8, device=packed.device)
    flat = ((packed.view(-1, 1) >> shifts) & 1).reshape(-1)[:n]
    return flat.bool().view(tuple(shape))


def save_mask_file(
    path: str | os.PathLike[str],
    mask: Mapping[str, torch.Tensor],
    metadata: Mapping[str, str],
) -> None:
    """Write a mask file (see the module docstring) atomically."""
    from mergekit_dpt.io import save_file

    for name, m in mask.items():
        if m.dtype != torch.bool:
            raise ParameterError(f"mask {name!r} has dtype {m.dtype}; mask files hold bool tensors")
    save_file(dict(mask), path, metadata)


def load_mask_file(path: str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    """The masks of a mask file as bool tensors (uint8 entries: nonzero is True); the checks of
    :func:`mergekit_dpt.checks.check_mask_file` refuse any other dtype."""
    from mergekit_dpt.checks import check_mask_file
    from mergekit_dpt.io import open_checkpoint

    with open_checkpoint(path) as ckpt:
        names = list(ckpt.keys())
        check_mask_file(ckpt, str(path), (), {n: tuple(ckpt.shape(n)) for n in names}, names, True)
        return {n: _as_bool(ckpt.get_tensor(n)) for n in names}


def _as_bool(mask: torch.Tensor) -> torch.Tensor:
    return mask if mask.dtype == torch.bool else mask != 0
