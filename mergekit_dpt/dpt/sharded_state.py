"""The training state of an FSDP-sharded DPT run: one file per rank, and one manifest.

``save_state(path)`` under ``sharding="fsdp"`` writes, beside ``path``, one state file per rank,
``<stem>.rank<r>-of-<W>.step<S>.safetensors`` (the format of :mod:`mergekit_dpt.dpt.state`, holding
that rank's local shards of every copy, mask and optimiser state, and the counters, log and every
rank's RNG states), then rank 0 writes the manifest at ``path`` (a state tree naming the shard files
and the step) and each rank removes the shard file of its previous save. Every write is atomic and
the file names carry the step, so a run killed at any moment leaves a manifest whose shards all
exist and belong to its step. Resuming needs the same number of ranks (the shards are FSDP2's dim-0
chunks of that world size).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from mergekit_dpt.dpt.resume import STATE_VERSION, DPTState, read_dpt_state, write_dpt_state
from mergekit_dpt.dpt.sharding import local
from mergekit_dpt.dpt.state import RESTART_HINT, read_state, write_state
from mergekit_dpt.errors import CheckpointError, ParameterError

MANIFEST_KEY = "sharded"


def shard_name(path: str | os.PathLike[str], rank: int, world: int, step: int) -> Path:
    target = Path(path)
    stem = target.name[: -len(".safetensors")] if target.name.endswith(".safetensors") else target.name
    return target.with_name(f"{stem}.rank{rank}-of-{world}.step{step}.safetensors")


def local_tree(obj: Any) -> Any:
    """``obj`` (a state dict, an optimiser state dict) with every DTensor replaced by its local shard."""
    if isinstance(obj, torch.Tensor):
        return local(obj.detach())
    if isinstance(obj, Mapping):
        return {k: local_tree(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(local_tree(v) for v in obj)
    return obj


def write_sharded(path: str | os.PathLike[str], state: DPTState, rank: int, world: int,
                  barrier: Any) -> Path:
    """Write this rank's shard, then (rank 0) the manifest; returns this rank's shard file."""
    mine = shard_name(path, rank, world, state.step)
    write_dpt_state(mine, state)
    barrier()
    if rank == 0:
        files = [shard_name(path, r, world, state.step).name for r in range(world)]
        write_state(path, {"version": STATE_VERSION, MANIFEST_KEY: {"world_size": world, "step": state.step,
                                                                     "files": files}})
    barrier()
    return mine


def read_manifest(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The manifest at ``path``, or None when ``path`` holds an unsharded state."""
    tree = read_state(path)
    entry = tree.get(MANIFEST_KEY)
    if entry is None:
        return None
    if not (isinstance(entry, dict) and isinstance(entry.get("files"), list) and isinstance(entry.get("step"), int)):
        raise CheckpointError(f"{path}: damaged sharded DPT state manifest; {RESTART_HINT}")
    return entry


def read_shard(path: str | os.PathLike[str], rank: int, world: int) -> tuple[DPTState, Path]:
    """This rank's state from the manifest at ``path`` (errors name the file and what to do)."""
    manifest = read_manifest(path)
    if manifest is None:
        raise ParameterError(f"{path} holds the state of an unsharded run; resume it with sharding='none', or, "
                             f"{RESTART_HINT}")
    saved_world = int(manifest.get("world_size", -1))
    if saved_world != world:
        raise ParameterError(f"{path} was written by an FSDP run on {saved_world} processes; resume it on as many "
                             f"(this run has {world}), or, {RESTART_HINT}")
    shard = Path(path).with_name(str(manifest["files"][rank]))
    if not shard.exists():
        raise CheckpointError(f"{path} names the shard {shard.name}, which is missing; {RESTART_HINT}")
    state = read_dpt_state(shard)
    if state.step != manifest["step"]:
        raise CheckpointError(f"{shard} holds step {state.step}, its manifest {path} step {manifest['step']}; "
                              f"{RESTART_HINT}")
    return state, shard


def read_unsharded(path: str | os.PathLike[str]) -> DPTState:
    """The state at ``path`` for an unsharded trainer; ParameterError when it is a sharded run's manifest."""
    tree = read_state(path)
    if MANIFEST_KEY in tree:
        raise ParameterError(f"{path} holds the state of an FSDP-sharded run; resume it with sharding='fsdp' on "
                             f"as many processes, or, {RESTART_HINT}")
    return DPTState.from_tree(tree, path)


@torch.no_grad()
def load_local(module: torch.nn.Module, optimizer: torch.optim.Optimizer, saved_module: Mapping[str, torch.Tensor],
               saved_optimizer: Mapping[str, Any]) -> None:
    """Copy a rank's saved local shards into a sharded copy and its optimiser."""
    current = module.state_dict()
    if sorted(current) != sorted(saved_module):
        raise KeyError(f"the saved copy has other tensors than the model: {sorted(set(current) ^ set(saved_module))}")
    for name, value in current.items():
        local(value).copy_(saved_module[name])
    params = [p for group in optimizer.param_groups for p in group["params"]]
    state = {}
    for index, entry in saved_optimizer["state"].items():
        param = params[int(index)]
        state[index] = {k: _like(v, param) for k, v in entry.items()}
    optimizer.load_state_dict({**saved_optimizer, "state": state})


def _like(value: Any, param: torch.Tensor) -> Any:
    """A saved local optimiser tensor as a DTensor laid out like ``param`` (scalars stay as they are)."""
    mesh = getattr(param, "device_mesh", None)
    if mesh is None or not isinstance(value, torch.Tensor) or value.shape != local(param).shape or value.dim() == 0:
        return value
    from torch.distributed.tensor import DTensor

    placements = getattr(param, "placements")  # noqa: B009 (a DTensor)
    return DTensor.from_local(value.to(local(param).device), mesh, placements, run_check=False, shape=param.shape,
                              stride=param.stride())


def remove_previous(previous: Path | None, current: Path) -> None:
    """Remove the shard file this rank wrote (or resumed from) before ``current``."""
    if previous is not None and previous != current and previous.exists():
        previous.unlink()
