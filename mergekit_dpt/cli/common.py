"""Options and helpers shared by the ``dptmerge`` commands."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

import click

F = TypeVar("F", bound=Callable[..., Any])


def stderr_console() -> Any:
    from rich.console import Console

    return Console(stderr=True)


def stdout_console() -> Any:
    from rich.console import Console

    return Console()


def echo_json(payload: Any) -> None:
    """Machine-readable output on stdout."""
    click.echo(json.dumps(payload, indent=2, sort_keys=False, default=str))


def include_exclude(func: F) -> F:
    func = click.option("--exclude", metavar="REGEX", help="Leave out tensors whose name matches REGEX.")(func)
    func = click.option("--include", metavar="REGEX", help="Only tensors whose name matches REGEX (re.search).")(func)
    return func


def allow_flags(func: F) -> F:
    func = click.option(
        "--allow-nonfinite", is_flag=True, help="Accept NaN/Inf values (they count as the largest magnitudes)."
    )(func)
    func = click.option(
        "--allow-missing", is_flag=True, help="Use only the tensors every input holds, and say which were left out."
    )(func)
    return func


def overwrite_flag(func: F) -> F:
    return click.option(
        "--overwrite", is_flag=True,
        help="Replace an existing output that mergekit_dpt did not write (it is moved to NAME.replaced-TIME, "
             "never deleted). Outputs of this toolkit are replaced without it; inputs never are.",
    )(func)


def quiet_flag(func: F) -> F:
    return click.option("-q", "--quiet", is_flag=True, help="No progress bar on stderr.")(func)


@contextmanager
def progress_bar(description: str, quiet: bool, total: int | None = None) -> Iterator[Callable[..., None]]:
    """A rich progress bar on stderr; yields ``update(done, total=None)`` (a no-op when quiet)."""
    if quiet or (not sys.stderr.isatty() and not _force_progress()):
        yield lambda *args, **kwargs: None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=stderr_console(),
        transient=True,
    ) as progress:
        task = progress.add_task(description, total=total)

        def update(done: int, total: int | None = None, description: str | None = None) -> None:
            progress.update(task, completed=done, total=total, description=description or progress.tasks[0].description)

        yield update


def _force_progress() -> bool:
    import os

    return os.environ.get("DPTMERGE_PROGRESS") == "1"
