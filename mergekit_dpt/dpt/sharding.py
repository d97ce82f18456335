"""FSDP2-sharded DPT: every task copy wrapped by ``torch.distributed.fsdp.fully_shard``.

``DPTTrainer(..., sharding="fsdp")`` (or ``sharding=FSDP(...)``) under ``torchrun`` shards each task
copy over a 1-D device mesh of all ranks: parameters, gradients, Adam state, the masks M_t and the
Theta_0 anchors of the reset step exist on each rank only for its local shard (``DTensor.to_local()``),
about 1/world of the unsharded trainer's memory. The user's ``loss(model, batch)`` is unchanged; it
must reach the parameters through module forwards, which is how FSDP2 unshards them: the root's own
parameters (those outside every wrapped block, a task head say) are unsharded from the model's
``forward`` until the backward pass, so a loss may call ``model.head(model(x))``; a submodule called
without the model's forward must be a wrap unit of its own (``FSDP(wrap=...)``).

Layout. FSDP2 shards every parameter on dim 0 like ``torch.chunk``: rank r holds rows
``[r * c, min((r + 1) * c, d0))`` with ``c = ceil(d0 / world)`` (the last ranks fewer or none), so
its local shard is the contiguous flat range ``[start, start + numel)`` of the unsharded parameter,
``start = r * c * prod(shape[1:])``. The global position order of the exact top-K (parameter, then
flat index of the unsharded tensor) is therefore (parameter, rank, local index), the same for every
world size; :func:`mergekit_dpt.select.sharded_topk` selects in it: from the few candidates at or
above the request stream's hint (two small all-gathers; the hint follows the threshold from step to
step, as in the single-process allocator), else from all-reduced histograms. Both run on the local
shards where they live (no host copy of a gradient or mask).

Mixed precision: ``FSDP(mixed_precision=MixedPrecisionPolicy(param_dtype=torch.bfloat16,
reduce_dtype=torch.float32))`` computes forward and backward in bf16 while the sharded parameters,
their gradients (reduced in fp32) and the optimiser state stay fp32: the selection runs on fp32
gradient magnitudes and the reset-outside-mask step restores the fp32 Theta_0 bit for bit.

``allocation="auto"`` probes the sharded first copy; its coverage is computed from all-reduced
histograms (:func:`mergekit_dpt.dpt.probe.sharded_coverage`). ``outside="shared"``: FSDP cannot
shard one tensor inside several copies, so every copy holds its own shards of the shared
parameters and, after each task's step, the other copies take that task's values (a local copy of
the shards, :meth:`mergekit_dpt.dpt.copies.TaskCopy.share`): the arithmetic of one shared tensor
updated by every task's optimiser in turn. :func:`~mergekit_dpt.dpt.joint_reasoning` takes
``sharding`` too. ``save_state`` and resume write and read one file per rank plus a manifest
(:mod:`mergekit_dpt.dpt.sharded_state`).

Memory. Theta_0 is kept as local shards too (:func:`local_theta0`: rank 0's weights broadcast one
tensor at a time, each rank keeping its rows), and the materials of ``result()`` are read and
written one gathered tensor at a time (:mod:`mergekit_dpt.dpt.streamed`). What stays whole on
every rank is the user's model (the trainer keeps no reference to it: drop it after building the
trainer to free it) and the buffers.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.select import (
    GATHER_FACTOR,
    GATHER_MIN,
    Allocation,
    Collective,
    EligiblePool,
    FreshRequest,
    Request,
    sharded_batch,
    sharded_topk,
)

WrapPolicy = Callable[[str, nn.Module], bool]  # (qualified name, module) -> wrap it in its own FSDP unit


@dataclass(frozen=True)
class FSDP:
    """Options of ``sharding="fsdp"``.

    ``wrap``: which submodules get their own ``fully_shard`` unit (default :func:`block_policy`:
    the outermost members of every ``nn.ModuleList``/``nn.Sequential`` that hold parameters, i.e.
    the transformer blocks); the root is always wrapped. ``mesh``: a 1-D ``DeviceMesh`` over every
    rank (default: one on the copies' device type). ``mixed_precision``: an FSDP2
    ``MixedPrecisionPolicy`` (see the module docstring). ``reshard_after_forward``: passed to
    ``fully_shard`` for the blocks, except the last one in module order, which the backward pass
    needs first: it and the root keep their parameters unsharded until backward (freeing them only
    to all-gather them again at once would be one more all-gather per step and copy). True (the
    default) frees every other block's parameters after its forward and all-gathers them again in
    backward: peak memory of about one block's unsharded parameters on top of the shards. False
    keeps them from forward to backward (one all-gather per block and step instead of two, as
    ZeRO-2 does): faster, most of all over slow links (gloo), at a peak of one whole copy's
    unsharded parameters (only one task copy runs forward and backward at a time).
    """

    wrap: WrapPolicy | None = None
    mesh: Any = None
    mixed_precision: Any = None
    reshard_after_forward: bool = True


def parse_sharding(value: str | FSDP | None) -> FSDP | None:
    """None for ``"none"`` (replicated copies; data parallel under torchrun), FSDP options for ``"fsdp"``."""
    if isinstance(value, FSDP):
        return value
    if value is None or value == "none":
        return None
    if value == "fsdp":
        return FSDP()
    raise ParameterError(f"sharding must be 'none', 'fsdp' or an FSDP(...) object, got {value!r}")


def block_policy(root: nn.Module) -> list[str]:
    """The default wrap units: outermost members of containers (``ModuleList``/``Sequential``) with parameters."""
    chosen: list[str] = []

    def visit(prefix: str, module: nn.Module) -> None:
        container = isinstance(module, (nn.ModuleList, nn.Sequential))
        for name, child in module.named_children():
            qual = f"{prefix}{name}"
            if container and any(True for _ in child.parameters()):
                chosen.append(qual)
            else:
                visit(qual + ".", child)

    visit("", root)
    return chosen


def shard_module(module: nn.Module, options: FSDP, device: torch.device | None = None) -> nn.Module:
    """Wrap ``module`` (in place) with ``fully_shard``: the policy's units, deepest first, then the root.
    ``device``: where the shards will live (default: the parameters' device; give it for a meta module)."""
    from torch.distributed.fsdp import fully_shard

    mesh = options.mesh if options.mesh is not None else default_mesh(module, device)
    if mesh.ndim != 1 or mesh.size() != dist.get_world_size():
        raise ParameterError(f"DPT's FSDP sharding needs a 1-D device mesh over all {dist.get_world_size()} ranks, "
                             f"got a mesh of shape {tuple(mesh.shape)}")
    kwargs: dict[str, Any] = {"mesh": mesh, "reshard_after_forward": options.reshard_after_forward}
    if options.mixed_precision is not None:
        kwargs["mp_policy"] = options.mixed_precision
    modules = dict(module.named_modules())
    if options.wrap is None:
        units = block_policy(module)
    else:
        units = [n for n, m in modules.items() if n and options.wrap(n, m)]
    order = {name: i for i, name in enumerate(modules)}
    last = max((n for n in units if not any(n.startswith(u + ".") for u in units)), key=order.__getitem__,
               default=None)  # the last outermost unit in module order: backward starts there
    for name in sorted(units, key=lambda n: -n.count(".")):
        fully_shard(modules[name], **{**kwargs, "reshard_after_forward": kwargs["reshard_after_forward"]
                                      and name != last})
    fully_shard(module, **{**kwargs, "reshard_after_forward": False})  # root: unsharded until backward
    return module


def default_mesh(module: nn.Module, device: torch.device | None = None) -> Any:
    from torch.distributed.device_mesh import init_device_mesh

    if not (dist.is_available() and dist.is_initialized()):
        raise ParameterError("sharding='fsdp' needs torch.distributed initialised: launch with torchrun and call "
                             "mergekit_dpt.dpt.init_from_env() before building the trainer")
    if device is None:
        device = next((p.device for p in module.parameters()), torch.device("cpu"))
    return init_device_mesh(device.type, (dist.get_world_size(),))


def local(t: torch.Tensor) -> torch.Tensor:
    """The local shard of a DTensor (sharing its storage); any other tensor itself."""
    to_local = getattr(t, "to_local", None)
    return to_local() if callable(to_local) else t


def shard_range(param: torch.Tensor, rank: int, world: int) -> tuple[int, int]:
    """``(start, numel)``: the flat range of the unsharded ``param`` held by ``rank`` (see the module docstring)."""
    shape = tuple(param.shape)
    if not shape:
        return (0, 1) if rank == 0 else (0, 0)
    inner = math.prod(shape[1:])
    chunk = -(-shape[0] // world)
    first = min(rank * chunk, shape[0])
    rows = max(0, min(chunk, shape[0] - first))
    return first * inner, rows * inner


def check_layout(name: str, param: torch.Tensor, rank: int, world: int) -> tuple[int, int]:
    """:func:`shard_range` of a sharded parameter, after checking FSDP2 laid it out that way."""
    placements = getattr(param, "placements", None)
    start, numel = shard_range(param, rank, world)
    ok = placements is not None and len(placements) == 1 and getattr(placements[0], "dim", None) == 0
    if not ok or local(param).numel() != numel:
        raise ParameterError(
            f"parameter {name!r} is not sharded on dim 0 of a 1-D mesh as FSDP2 does by default "
            f"(placements {placements}); DPT's exact top-K needs that layout"
        )
    return start, numel


def collective(device: torch.device) -> Collective:
    """The all-reduce / all-gather of the selector's histograms over the default process group."""
    on = device if dist.get_backend() == "nccl" else torch.device("cpu")
    world = dist.get_world_size()

    def all_reduce(t: torch.Tensor) -> None:
        moved = t.to(on)
        dist.all_reduce(moved)
        t.copy_(moved.cpu())

    def all_gather(t: torch.Tensor) -> torch.Tensor:
        moved = t.to(on)
        parts = [torch.empty_like(moved) for _ in range(world)]
        dist.all_gather(parts, moved)
        return torch.stack(parts).cpu()

    return Collective(all_reduce, all_gather, dist.get_rank())


class ShardedAllocator:
    """The trainer's allocator over local shards: the same ``select`` as ``TopKAllocator`` (exact
    top-k, ties by global position), answered by :func:`mergekit_dpt.select.sharded_topk`: first its
    hinted gather (one local pass, two small all-gathers) with the stream's hint, retried once lower,
    then the histogram passes. Hints are the same on every rank (derived from all-gathered keys).
    :meth:`select_all` answers a step's new coordinates of every task in one batch (two all-gathers)."""

    def __init__(self, names: Sequence[str], shapes: Mapping[str, torch.Size], device: torch.device) -> None:
        self.names, self.shapes = list(names), dict(shapes)
        self.comm, self.device = collective(device), device
        self.hints: dict[str, float] = {}  # per request stream (saved with a training state)

    def select(self, grads: Mapping[str, torch.Tensor | None], count: int, pool: EligiblePool,
               stream: str) -> Allocation:
        if count <= 0:
            return Allocation({}, 0, 0.0, True)
        masks = {n: pool.full(n) for n in self.names}
        values = self._values(grads, next(iter(masks.values())).device)
        hint = self.hints.get(stream, 0.0)
        found = sharded_topk(values, self.names, count, self.comm, masks, hint=hint)  # on the shards' device
        self.hints[stream] = found.next_hint
        return Allocation(dict(found.index), found.count, found.threshold, found.gathered)

    def select_all(self, requests: Sequence[Request], apply: Callable[[Request, Allocation], None]) -> None:
        """``requests`` in order, each after ``apply`` recorded the earlier answers. A leading run of
        fresh requests with hints (every task's new coordinates of a step, without forced overlap) is
        answered by :func:`mergekit_dpt.select.sharded_batch` in two all-gathers for all of them; the
        rest (forced overlap, a hint that does not settle) one by one with :meth:`select`."""
        fresh = list(itertools.takewhile(lambda r: r.fresh and r.count > 0, requests))
        answers = []
        if len(fresh) > 1:
            batch = [FreshRequest(self._values(r.grads, self.device), r.count, r.pool.full,  # masks made lazily
                                  self.hints.get(r.stream, 0.0), max(GATHER_FACTOR * r.count, GATHER_MIN))
                     for r in fresh]
            answers = sharded_batch(batch, self.names, self.comm)
        for req, found in zip(requests, answers):
            self.hints[req.stream] = found.next_hint
            apply(req, Allocation(dict(found.index), found.count, found.threshold, True))
        for req in requests[len(answers):]:
            apply(req, self.select(req.grads, req.count, req.pool, req.stream))

    def _values(self, grads: Mapping[str, torch.Tensor | None], device: torch.device) -> dict[str, torch.Tensor]:
        return {n: local(g).detach().float() if (g := grads.get(n)) is not None
                else torch.zeros(self.shapes[n], device=device) for n in self.names}


@torch.no_grad()
def gather_full(tensor: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """The unsharded value (on the CPU) of ``tensor``: a DTensor, or a local shard laid out like the
    sharded parameter ``like`` (a collective every rank must call); any other tensor as it is, on the CPU."""
    full_tensor = getattr(tensor, "full_tensor", None)
    if callable(full_tensor):
        return full_tensor().cpu()
    if getattr(like, "device_mesh", None) is None:  # not sharded
        return tensor.detach().cpu()
    from torch.distributed.tensor import DTensor

    raw = tensor.view(torch.uint8) if tensor.dtype == torch.bool else tensor  # collectives move bytes
    raw = raw.to(local(like).device)  # a shard kept on the CPU joins the mesh's device
    stride = torch.empty(like.shape, device="meta").stride()
    mesh, placements = getattr(like, "device_mesh"), getattr(like, "placements")  # noqa: B009 (a DTensor)
    wrapped = DTensor.from_local(raw, mesh, placements, run_check=False, shape=like.shape, stride=stride)
    full = wrapped.full_tensor().cpu()
    return full.view(torch.bool) if tensor.dtype == torch.bool else full


def local_rows(full: torch.Tensor, rank: int, world: int) -> torch.Tensor:
    """This rank's dim-0 shard of the unsharded ``full`` (FSDP2's layout, :func:`shard_range`), a copy."""
    start, numel = shard_range(full, rank, world)
    shape = (numel // max(1, math.prod(full.shape[1:])), *full.shape[1:]) if full.dim() else ()
    return full.reshape(-1)[start : start + numel].reshape(shape).clone()


@torch.no_grad()
def local_theta0(model: nn.Module, rank: int, world: int, comm: torch.device) -> dict[str, torch.Tensor]:
    """Theta_0 of every state_dict entry as this rank keeps it: rank 0's value broadcast one tensor
    at a time (through ``comm``, the collectives' device); parameters as their local dim-0 shard,
    buffers whole. On the CPU; tied weights are one tensor."""
    params = {id(p) for p in model.parameters()}
    out: dict[str, torch.Tensor] = {}
    seen: dict[int, torch.Tensor] = {}
    for name, value in model.state_dict(keep_vars=True).items():
        if id(value) in seen:
            out[name] = seen[id(value)]
            continue
        full = value.detach().to(comm, copy=True)
        if world > 1:
            dist.broadcast(full, src=0)
        kept = local_rows(full, rank, world) if id(value) in params else full
        out[name] = seen[id(value)] = kept.cpu() if kept.device.type != "cpu" else kept
        del full
    return out


def gather_state(module: nn.Module) -> dict[str, torch.Tensor]:
    """The full state dict of a module on the CPU; sharded, one tensor gathered at a time (collective)."""
    return {k: gather_full(v.detach(), v) for k, v in module.state_dict().items()}


def gather_masks(masks: Mapping[str, torch.Tensor], params: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Full bool masks (CPU copies) from their local shards laid out like ``params``, one at a time."""
    return {n: gather_full(m, params[n]).clone() for n, m in masks.items()}


def global_counts(counts: Mapping[str, int], device: torch.device) -> dict[str, int]:
    """Per-tensor counts summed over the ranks (one collective)."""
    names = list(counts)
    total = torch.tensor([counts[n] for n in names], dtype=torch.int64)
    collective(device).all_reduce(total)
    return dict(zip(names, (int(v) for v in total.tolist())))


def global_totals(masks: Any, device: torch.device) -> None:
    """After loading local masks: set a :class:`~mergekit_dpt.dpt.masks.MaskSet`'s totals to the
    sums over the ranks (one collective)."""
    counts = {f"{t}/{n}": c for t in masks.tasks for n, c in masks.counts[t].items()}
    counts.update({f"/assigned/{n}": int(torch.count_nonzero(a)) for n, a in masks.assigned.items()})
    summed = global_counts(counts, device)
    masks.totals = {t: sum(summed[f"{t}/{n}"] for n in masks.counts[t]) for t in masks.tasks}
    masks.assigned_total = sum(summed[f"/assigned/{n}"] for n in masks.assigned)
