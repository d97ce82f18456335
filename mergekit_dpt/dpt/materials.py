"""The outcome of a DPT run: material checkpoints, their masks, the log, and how they are saved.

``DPTResult.save(folder)`` writes (only on rank 0 under ``torchrun``; under FSDP every rank must call
it: each tensor is gathered in turn and written by rank 0, :mod:`mergekit_dpt.dpt.streamed`)::

    folder/base.safetensors          Theta_0, the full state dict the run started from (kind "base")
    folder/<task>.safetensors        the material f_t: its full state dict (kind "material")
    folder/<task>.mask.safetensors   what the task contributes to a merge: M_t over the scope, plus the
                                     out-of-scope coordinates its copy changed (kind "mask"; format in
                                     mergekit_dpt.dpt.masks)
    folder/run.json                  the run record: options, scope, schedule, budgets, mask sizes, files
    folder/log.jsonl                 the step log (format in mergekit_dpt.dpt.log)

Materials are ordinary checkpoints, so ``dptmerge extract/analyze/merge --base folder/base.safetensors``
work on them directly, and the mask files are ``merge --mask TASK=FILE`` inputs (``merge`` also finds
``<task>.mask.safetensors`` beside a material by itself). Every file carries the
provenance record with ``run`` (the run record) and, when the trainer was given layer-group rules,
those rules under ``mergekit_dpt.groups`` (the analysis then groups the same way).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mergekit_dpt.dpt import distributed as ddp
from mergekit_dpt.dpt.masks import bits
from mergekit_dpt.dpt.streamed import ShardedTensors, count_true, infos_of, write_streamed
from mergekit_dpt.groups import GroupRules, assign_groups
from mergekit_dpt.io.info import TensorInfo
from mergekit_dpt.io.owned_files import write_owned
from mergekit_dpt.provenance import provenance


@dataclass
class DPTResult:
    """Materials (full state dicts on the CPU), masks (bool, scoped parameters), log and run record.

    Under FSDP ``base``, ``materials[t]`` and ``masks[t]`` are
    :class:`~mergekit_dpt.dpt.streamed.ShardedTensors`: reading one tensor gathers it, a collective
    that every rank must make in the same order (so must every method here that reads tensors).
    """

    tasks: tuple[str, ...]
    base: Mapping[str, torch.Tensor]
    materials: dict[str, Mapping[str, torch.Tensor]]
    masks: dict[str, Mapping[str, torch.Tensor]]
    models: dict[str, nn.Module] = field(repr=False)
    aliases: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    log: list[dict[str, Any]] = field(default_factory=list, repr=False)
    record: dict[str, Any] = field(default_factory=dict, repr=False)
    rules: GroupRules | None = None

    def task_vector(self, task: str) -> dict[str, torch.Tensor]:
        """tau_t = f_t - Theta_0 over the floating tensors (float32, or float64 where stored so)."""
        out = {}
        for name, value in self.materials[task].items():
            if value.is_floating_point():
                wide = torch.float64 if value.dtype == torch.float64 else torch.float32
                out[name] = value.to(wide) - self.base[name].to(wide)
        return out

    def mask_file_tensors(self, task: str,
                          owned: Mapping[str, torch.Tensor] | None = None) -> Mapping[str, torch.Tensor]:
        """What ``task`` may contribute to a merge, keyed by every state_dict name (tied weights under
        each alias): its DPT mask over the scope, plus the coordinates of out-of-scope parameters its
        copy changed (``owned``, default :meth:`outside_owned`). Read lazily (sharded masks are
        gathered on access)."""
        owned = self.outside_owned(task) if owned is None else owned
        return _Aliased({**dict.fromkeys(self.masks[task], self.masks[task]), **dict.fromkeys(owned, owned)},
                        self.aliases)

    def outside_owned(self, task: str) -> dict[str, torch.Tensor]:
        """Out-of-scope coordinates ``task`` contributes: under ``own`` those its copy changed (its own
        head, say); under ``shared`` every changed one, for the first task only (so that a summing merge
        counts the shared change once); under ``freeze`` none."""
        config = self.record.get("config") or {}
        policy = config.get("outside", "own")
        out = {}
        if not (policy == "freeze" or (policy == "shared" and task != self.tasks[0])):
            material = self.materials[task]
            for name in self.record.get("outside_params") or []:
                changed = _changed(material, self.base, name)
                if bool(changed.any()):
                    out[name] = changed
        return out

    def save(self, folder: str | os.PathLike[str], *, metadata: Mapping[str, str] | None = None) -> dict[str, Path]:
        """Write the files listed in the module docstring; ``metadata`` is added to every checkpoint.

        Returns ``{"base": path, "<task>": path, "<task>.mask": path, "run": path, "log": path}``;
        on ranks other than 0 nothing is written and ``{}`` is returned.
        """
        sharded = isinstance(self.base, ShardedTensors)
        main = ddp.is_main()
        if not (main or sharded):
            return {}
        root = Path(folder)
        if main:
            root.mkdir(parents=True, exist_ok=True)
        extra = dict(metadata or {})
        if self.rules is not None:
            extra.update(self.rules.to_metadata())
        paths = {"base": root / "base.safetensors"}
        write_streamed(paths["base"], self.base, {**provenance("base", run=self.record), **extra}, main=main)
        for task in self.tasks:
            paths[task] = root / f"{task}.safetensors"
            meta = {**provenance("material", task=task, run=self.record), **extra}
            write_streamed(paths[task], self.materials[task], meta, main=main)
            paths[f"{task}.mask"] = root / f"{task}.mask.safetensors"
            owned = self.outside_owned(task)
            tensors = self.mask_file_tensors(task, owned)
            write_streamed(paths[f"{task}.mask"], tensors, self._mask_metadata(task, tensors, owned), main=main)
        if not main:
            return {}
        paths["run"] = root / "run.json"
        files = {k: p.name for k, p in paths.items()}
        _write_text(paths["run"], json.dumps({**self.record, "files": files}, indent=2, sort_keys=True) + "\n")
        paths["log"] = root / "log.jsonl"
        _write_text(paths["log"], "".join(json.dumps(r, sort_keys=True) + "\n" for r in self.log))
        return paths

    def _mask_metadata(self, task: str, tensors: Mapping[str, torch.Tensor],
                       owned: Mapping[str, torch.Tensor]) -> dict[str, str]:
        schedule = self.record.get("schedule") or {}
        return provenance(
            "mask", task=task, complete=True, scope=self.record.get("scope"),
            scope_size=schedule.get("scope_size"), budget=(schedule.get("budgets") or {}).get(task),
            scope_count=sum(count_true(self.masks[task]).values()),
            outside=sorted(owned),
            count=sum(count_true(tensors).values()), run=self.record,
        )

    def group_counts(self, task: str) -> dict[str, int]:
        """|M_t| per layer group."""
        group_of, order = assign_groups(list(self.masks[task]), self.rules)
        out = dict.fromkeys(order, 0)
        for name, mask in self.masks[task].items():
            out[group_of[name]] += int(torch.count_nonzero(mask))
        return out

    def summary(self) -> str:
        """A short plain-text report: schedule, and per task its mask size, share and last loss."""
        schedule = self.record.get("schedule") or {}
        size = int(schedule.get("scope_size") or sum(m.numel() for m in next(iter(self.masks.values())).values()))
        lines = [
            f"DPT run: {len(self.tasks)} tasks, scope {self.record.get('scope')!r} ({size:,} coordinates), "
            f"{schedule.get('total_steps')} steps ({schedule.get('growth_steps')} growing masks)",
        ]
        last = self.log[-1]["loss"] if self.log else {}
        budgets = schedule.get("budgets") or {}
        for task in self.tasks:
            owned = sum(int(torch.count_nonzero(m)) for m in self.masks[task].values())
            budget = f"; budget {budgets[task]:,}" if task in budgets else ""
            loss = f"{last[task]:.6g}" if task in last else "n/a"
            lines.append(f"  {task}: owns {owned:,} ({100.0 * owned / max(size, 1):.2f}% of the scope{budget}), "
                         f"last loss {loss}")
            counts = self.group_counts(task)
            top = sorted(counts.items(), key=lambda kv: -kv[1])[:4]
            lines.append("    by group: " + ", ".join(f"{g} {n:,}" for g, n in top))
        overlap = _pairwise_overlap(self.masks, self.tasks)
        if overlap:
            lines.append("  shared coordinates: " + ", ".join(f"{a}&{b} {n:,}" for (a, b), n in overlap.items()))
        return "\n".join(lines)


def _pairwise_overlap(
    masks: Mapping[str, Mapping[str, torch.Tensor]], tasks: Sequence[str]
) -> dict[tuple[str, str], int]:
    out = {}
    for i, a in enumerate(tasks):
        for b in tasks[i + 1 :]:
            out[(a, b)] = sum(int(torch.count_nonzero(masks[a][n] & masks[b][n])) for n in masks[a])
    return out


def _changed(material: Mapping[str, torch.Tensor], base: Mapping[str, torch.Tensor], name: str) -> torch.Tensor:
    """Where ``material[name]`` differs from ``base[name]`` bit for bit (sharded: compared on the local
    shards, then the bool mask is gathered)."""
    if isinstance(material, ShardedTensors) and isinstance(base, ShardedTensors):
        here = bits(material.local(name)) != bits(base.local(name))
        return ShardedTensors({name: here}, {name: material.shards[name]})[name]
    return bits(material[name]) != bits(base[name])


class _Aliased(Mapping[str, torch.Tensor]):
    """A mask file's tensors: every alias of each name, read from the mapping that holds the name."""

    def __init__(self, sources: Mapping[str, Mapping[str, torch.Tensor]], aliases: Mapping[str, Sequence[str]]) -> None:
        self._source = {alias: (name, source) for name, source in sources.items()
                        for alias in aliases.get(name, (name,))}

    def __getitem__(self, alias: str) -> torch.Tensor:
        name, source = self._source[alias]
        return source[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._source)

    def __len__(self) -> int:
        return len(self._source)

    def info(self, alias: str) -> TensorInfo:
        name, source = self._source[alias]
        found = infos_of(source, [name])[0]
        return TensorInfo(alias, found.shape, found.dtype)

    def counts(self) -> dict[str, int]:
        """True entries per alias (each source counted once, sharded ones with one collective)."""
        per_source: dict[int, dict[str, int]] = {}
        for _, source in self._source.values():
            if id(source) not in per_source:
                per_source[id(source)] = count_true(source)
        return {alias: per_source[id(source)][name] for alias, (name, source) in self._source.items()}


def _write_text(path: Path, text: str) -> None:
    write_owned(path, text)
