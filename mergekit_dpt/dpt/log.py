"""Observability of a DPT run: a JSON-lines step log and a rich progress bar.

Every logged step is one JSON object (one line of ``log.jsonl``)::

    {"step": 12, "epoch": 0, "phase": "growth",            # step = steps completed so far (1-based)
     "loss": {"plan": 0.41, "pred": 0.77},                 # each task's loss at this step
     "new": {"plan": 1024, "pred": 1024},                  # coordinates allocated at this step
     "size": {"plan": 12288, "pred": 12288},               # |M_t| after the step
     "groups": {"plan": {"L0": 310, ...}, "pred": {...}}}  # |M_t| per layer group after the step

``groups`` uses the layer groups of :mod:`mergekit_dpt.groups` (the user's rules, else
``auto_group``) and appears on growth steps only (masks do not change afterwards), so the paper's
mask-evolution figure is ``groups[task][group]`` against ``step``. Steps are logged every
``log_every`` steps, plus the last growth step and the last step.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from mergekit_dpt.groups import GroupRules, assign_groups


class StepLog:
    """The step records of a run, in memory and (optionally) appended to a JSON-lines file."""

    def __init__(
        self,
        names: Sequence[str],
        rules: GroupRules | None,
        every: int = 1,
        path: str | os.PathLike[str] | None = None,
    ) -> None:
        self.group_of, self.order = assign_groups(list(names), rules)
        self.every = max(1, every)
        self.path = Path(path) if path is not None else None
        self.records: list[dict[str, Any]] = []
        self.enabled = True  # False on ranks other than 0
        self._file_started = False

    def group_counts(self, counts: Mapping[str, int]) -> dict[str, int]:
        """Per-tensor counts summed per layer group (every group listed, in display order)."""
        out = dict.fromkeys(self.order, 0)
        for name, n in counts.items():
            out[self.group_of[name]] += n
        return out

    def wants(self, step: int, growth_steps: int, total_steps: int) -> bool:
        return step % self.every == 0 or step in (growth_steps, total_steps)

    def add(self, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        self.records.append(record)
        if self.path is None:
            return
        if not self._file_started:
            self._rewrite(self.records)
            return
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(record, sort_keys=True) + "\n")

    def restore(self, records: Sequence[dict[str, Any]]) -> None:
        """Continue from a saved state: keep exactly its records (lines logged after it are dropped)."""
        self.records = [dict(r) for r in records]
        if self.enabled and self.path is not None:
            self._rewrite(self.records)

    def _rewrite(self, records: Sequence[dict[str, Any]]) -> None:
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        temp = self.path.with_name(f".{self.path.name}.tmp")
        with open(temp, "w", encoding="utf-8") as fh:
            for record in records:
                fh.write(json.dumps(record, sort_keys=True) + "\n")
        os.replace(temp, self.path)
        self._file_started = True


def read_log(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The records of a ``log.jsonl`` file (a torn last line, from a killed run, is skipped)."""
    records = []
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            with contextlib.suppress(json.JSONDecodeError):
                records.append(json.loads(line))
    return records


@contextlib.contextmanager
def progress_bar(enabled: bool, total: int, completed: int, description: str) -> Iterator[ProgressHandle]:
    """A rich progress bar on stderr (a silent handle when disabled)."""
    if not enabled:
        yield ProgressHandle(None, None)
        return
    bar = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=Console(stderr=True),
    )
    with bar:
        task_id = bar.add_task(description, total=total, completed=completed, info="")
        yield ProgressHandle(bar, task_id)


class ProgressHandle:
    """Advance the bar by one step, showing the phase and the losses."""

    def __init__(self, bar: Progress | None, task_id: Any) -> None:
        self._bar, self._task_id = bar, task_id

    def step(self, phase: str, losses: Mapping[str, float]) -> None:
        if self._bar is None:
            return
        info = "  ".join(f"{t} {v:.4g}" for t, v in losses.items())
        self._bar.update(self._task_id, advance=1, description=f"DPT {phase}", info=info)
