"""Progress of the study's stages on stderr: a rich bar while a stage runs, one summary line after.

    reporter = Reporter()
    with reporter.stage("pretrain", total=120) as stage:
        ...; stage.advance(info="loss 0.41")
        stage.summary = "val plan ADE 0.31"
    # -> "[  12.3 s] pretrain: val plan ADE 0.31"

``Reporter(enabled=False)`` is silent (tests, ``--quiet``); ``bars=False`` prints the lines only (worker
processes, whose bars would garble each other's). ``TickingLoader`` wraps a batch loader so
a training loop without hooks (``mtl_train``, ``joint_reasoning``) still moves a bar.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


class StageHandle:
    """What a running stage reports: progress steps and a closing one-line summary."""

    def __init__(self, progress: Progress | None, task: Any) -> None:
        self._progress, self._task = progress, task
        self.summary = ""

    def advance(self, n: int = 1, info: str = "") -> None:
        if self._progress is not None:
            self._progress.update(self._task, advance=n, info=info)

    def update(self, completed: int, total: int | None = None, info: str = "") -> None:
        if self._progress is not None:
            self._progress.update(self._task, completed=completed, total=total, info=info)


class Reporter:
    """Stage bars and summaries on stderr; records every stage's wall time in ``timings``."""

    def __init__(self, enabled: bool = True, console: Console | None = None, bars: bool = True) -> None:
        self.enabled, self.bars = enabled, bars
        self.console = console or Console(stderr=True)
        self.timings: dict[str, float] = {}
        self.start = time.perf_counter()

    @contextlib.contextmanager
    def stage(self, name: str, total: int | None = None, bar: bool = True) -> Iterator[StageHandle]:
        start = time.perf_counter()
        if not self.enabled or not bar or not self.bars:
            handle = StageHandle(None, None)
            if self.enabled:
                self.console.print(f"[dim]-> {name} ...[/dim]")
            yield handle
        else:
            progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                                console=self.console, transient=True)
            with progress:
                handle = StageHandle(progress, progress.add_task(name, total=total, info=""))
                yield handle
        seconds = time.perf_counter() - start
        self.timings[name] = self.timings.get(name, 0.0) + seconds
        self.line(f"[{seconds:7.1f} s] {name}" + (f": {handle.summary}" if handle.summary else ""))

    def line(self, text: str) -> None:
        if self.enabled:
            self.console.print(text, markup=False, highlight=False, soft_wrap=True)

    def elapsed(self) -> float:
        return time.perf_counter() - self.start


class TickingLoader:
    """A batch loader that advances a stage's bar per batch (``len``, ``set_epoch`` pass through)."""

    def __init__(self, loader: Any, handle: StageHandle) -> None:
        self.loader, self.handle = loader, handle

    def __len__(self) -> int:
        return len(self.loader)

    def set_epoch(self, epoch: int) -> None:
        self.loader.set_epoch(epoch)

    def __iter__(self) -> Iterator[Any]:
        for batch in self.loader:
            yield batch
            self.handle.advance()
