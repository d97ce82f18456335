"""Data-parallel DPT under ``torchrun`` (gloo on CPU, nccl on GPU).

Every rank holds all N task copies and feeds its own shard of each global batch (give each rank its
own loader, e.g. with a ``DistributedSampler``; the trainer calls ``set_epoch`` on loaders and their
samplers). After each task's backward pass the gradients of that task's copy are averaged over the
ranks, *before* the top-K selection, so every rank allocates the same coordinates and applies the same
update: this is the arithmetic of ``DistributedDataParallel`` (mean over ranks). The trainer does the
all-reduce itself rather than wrapping copies in ``DistributedDataParallel``, because a DPT loss is an
arbitrary ``loss(model, batch)`` that may call submodules or methods of the model directly (which a DDP
wrapper would bypass), and each task leaves other parameters unused. Initial weights are broadcast
from rank 0; only rank 0 writes files.

A gradient that is missing (``None``) on every rank stays missing, as in a single process; one missing
on some ranks only counts as zeros there.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

BUCKET_BYTES = 25 * 2**20  # gradients are all-reduced in flat buckets of about this size (as DDP)


def is_distributed() -> bool:
    return dist.is_available() and dist.is_initialized()


def rank() -> int:
    return dist.get_rank() if is_distributed() else 0


def world_size() -> int:
    return dist.get_world_size() if is_distributed() else 1


def is_main() -> bool:
    return rank() == 0


def init_from_env(backend: str | None = None) -> bool:
    """Initialise the process group from ``torchrun``'s environment; returns whether distributed.

    Does nothing outside ``torchrun`` (no ``WORLD_SIZE`` > 1) or when already initialised. The backend
    defaults to nccl when CUDA is available, else gloo; with CUDA the rank's device is ``LOCAL_RANK``.
    """
    if is_distributed():
        return True
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return False
    cuda = torch.cuda.is_available()
    if cuda:
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dist.init_process_group(backend or ("nccl" if cuda else "gloo"))
    return True


def comm_device(device: torch.device) -> torch.device:
    """Where collective tensors must live: the CUDA device under nccl, else the CPU."""
    if is_distributed() and dist.get_backend() == "nccl":
        return device if device.type == "cuda" else torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu") if device.type != "cuda" else device


@torch.no_grad()
def broadcast_module(module: nn.Module) -> None:
    """Copy rank 0's parameters and buffers to every rank (no-op in a single process)."""
    if not is_distributed():
        return
    for tensor in module.state_dict(keep_vars=True).values():
        dist.broadcast(tensor.data if isinstance(tensor, nn.Parameter) else tensor, src=0)


@torch.no_grad()
def average_gradients(params: Sequence[torch.nn.Parameter]) -> None:
    """Replace each ``.grad`` by its mean over the ranks (no-op in a single process)."""
    if not is_distributed() or not params:
        return
    for p, g in zip(params, average_tensors([p.grad for p in params], params)):
        p.grad = g


@torch.no_grad()
def average_tensors(
    tensors: Sequence[torch.Tensor | None], like: Sequence[torch.Tensor]
) -> list[torch.Tensor | None]:
    """The mean over the ranks of each tensor; ``None`` counts as zeros shaped like ``like[i]``, and
    stays ``None`` when it is ``None`` on every rank. Reduced in flat buckets; exact for 2 ranks."""
    out = list(tensors)
    if not is_distributed() or not out:
        return out
    world = world_size()
    present = torch.tensor([t is not None for t in out], dtype=torch.int32, device=comm_device(like[0].device))
    dist.all_reduce(present)
    used: list[torch.Tensor] = []
    for i, flag in enumerate(present.tolist()):
        if flag > 0:
            if out[i] is None:
                out[i] = torch.zeros_like(like[i])
            used.append(out[i])  # type: ignore[arg-type]
    for bucket in _buckets(used):
        flat = torch.cat([t.reshape(-1) for t in bucket])
        dist.all_reduce(flat)
        flat.div_(world)
        offset = 0
        for t in bucket:
            t.copy_(flat[offset : offset + t.numel()].view_as(t))
            offset += t.numel()
    return out


def _buckets(tensors: Sequence[torch.Tensor]) -> list[list[torch.Tensor]]:
    """Consecutive groups of tensors of one dtype and device, about BUCKET_BYTES each."""
    buckets: list[list[torch.Tensor]] = []
    size = 0
    for t in tensors:
        nbytes = t.numel() * t.element_size()
        if buckets and buckets[-1][0].dtype == t.dtype and buckets[-1][0].device == t.device \
                and size + nbytes <= BUCKET_BYTES:
            buckets[-1].append(t)
            size += nbytes
        else:
            buckets.append([t])
            size = nbytes
    return buckets


def mean_over_ranks(values: Sequence[torch.Tensor]) -> list[float]:
    """Scalar tensors averaged over the ranks, as floats (one collective for all of them)."""
    if not values:
        return []
    dtype = torch.float64 if any(v.dtype == torch.float64 for v in values) else torch.float32
    stacked = torch.stack([v.detach().reshape(()).to(dtype) for v in values])
    if is_distributed():
        stacked = stacked.to(comm_device(stacked.device))
        dist.all_reduce(stacked)
        stacked.div_(world_size())
    return [float(v) for v in stacked.tolist()]


def barrier() -> None:
    if is_distributed():
        dist.barrier()


def gather_objects(obj: Any) -> list[Any]:
    """Every rank's ``obj`` (a list of one element in a single process)."""
    if not is_distributed():
        return [obj]
    out: list[Any] = [None] * world_size()
    dist.all_gather_object(out, obj)
    return out
