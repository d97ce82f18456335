"""Options and helpers shared by the ``dptmerge`` commands."""

from __future__ import annotations

import functools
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


ALLOW_MISSING_HELP = ("Use only the tensors every input holds ('merge' copies the others from the base); each "
                      "left-out tensor is named on stderr and recorded in the output metadata.")
ALLOW_NONFINITE_HELP = ("Accept NaN/Inf input values (they count as the largest magnitudes; 'merge' and 'extract' "
                        "also write tensors that overflow, with a warning giving the counts) instead of refusing.")
_OPTION_FLAGS = ("base", "names", "task_vectors", "include", "exclude", "allow_missing", "allow_nonfinite", "dtype")


def input_options(
    *,
    base_help: str,
    base_required: bool = False,
    dtype: tuple[list[str], str | None, str] | None = None,
    names: bool = True,
) -> Callable[[F], F]:
    """The input flags shared by ``merge``, ``analyze`` and ``extract``, handed to the command as one
    :class:`~mergekit_dpt.taskvector.options.InputOptions` keyword argument ``options``.

    ``dtype``: (choices, default, help) of ``--dtype``, or None for a command without an output dtype;
    ``names``: whether the command takes several inputs (``--names`` and ``--task-vectors``).
    """

    def decorate(func: F) -> F:
        @functools.wraps(func)
        def command(**kwargs: Any) -> Any:
            from mergekit_dpt.taskvector.options import InputOptions

            given = {key: kwargs.pop(key) for key in _OPTION_FLAGS if key in kwargs}
            return func(options=InputOptions(**given), **kwargs)

        wrapped: Any = command
        if dtype is not None:
            choices, default, help_text = dtype
            wrapped = click.option("--dtype", type=click.Choice(choices), default=default,
                                   show_default=default is not None, help=help_text)(wrapped)
        wrapped = click.option("--allow-nonfinite", is_flag=True, help=ALLOW_NONFINITE_HELP)(wrapped)
        wrapped = click.option("--allow-missing", is_flag=True, help=ALLOW_MISSING_HELP)(wrapped)
        wrapped = include_exclude(wrapped)
        if names:
            wrapped = click.option("--task-vectors", is_flag=True,
                                   help="Treat inputs without mergekit_dpt metadata as task vectors.")(wrapped)
            wrapped = click.option("--names", metavar="A,B,...", help="Task names (default: the input file stems).")(
                wrapped)
        wrapped = click.option("--base", required=base_required, type=click.Path(dir_okay=True), help=base_help)(
            wrapped)
        return wrapped

    return decorate


def include_exclude(func: F) -> F:
    func = click.option("--exclude", metavar="REGEX", help="Leave out tensors whose name matches REGEX.")(func)
    func = click.option("--include", metavar="REGEX", help="Only tensors whose name matches REGEX (re.search).")(func)
    return func


def overwrite_flag(func: F) -> F:
    return click.option(
        "--overwrite", is_flag=True,
        help="Replace an existing output that mergekit_dpt did not write (it is moved to NAME.replaced-TIME, "
             "never deleted). Outputs of this toolkit are replaced without it; inputs never are.",
    )(func)


def quiet_flag(func: F) -> F:
    return click.option("-q", "--quiet", is_flag=True,
                        help="Errors and warnings only: no progress bar, no summary line (a report or --json "
                             "asked for still prints).")(func)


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


def lora_summary(report: Any, output: str) -> list[str]:
    """What ``--to-lora`` wrote, in a few lines (``merge`` and ``extract``)."""
    lora, saved, left = report.routed("lora"), report.routed("modules_to_save"), report.routed("left_out")
    ranks = sorted({t.rank for t in lora})
    lines = [f"wrote {output}: {len(lora)} LoRA tensors (rank {', '.join(map(str, ranks)) or '-'}), "
             f"{len(saved)} in modules_to_save, {report.adapter_params:,} adapter parameters; "
             f"relative error {report.total_error:.3g} in total"]
    worst = sorted(lora, key=lambda t: -t.error)[:5]
    lines += [f"  {t.name}: rank {t.rank}, relative error {t.error:.3g}" for t in worst]
    if left:
        lines.append(f"left out {len(left)} changed tensor(s): " + "; ".join(f"{t.name} ({t.reason})" for t in left))
    return lines
