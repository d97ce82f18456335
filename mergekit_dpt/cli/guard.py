"""What every command runs inside: SIGTERM/SIGHUP abort like Ctrl-C, warnings print as one clean line.

A signal handler raises :class:`Interrupted` in the main thread, so the same ``except BaseException``
paths that clean up after Ctrl-C (the writers' temp files, partial folders) run for a ``kill`` or a
closed terminal too; the command then exits with 128 + the signal number and one line saying so.
"""

from __future__ import annotations

import signal
import threading
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any, TextIO

import click

ABORT_SIGNALS = tuple(getattr(signal, name) for name in ("SIGTERM", "SIGHUP") if hasattr(signal, name))


class Interrupted(KeyboardInterrupt):
    """A termination signal arrived; unwinds like Ctrl-C so every writer aborts and cleans up."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        super().__init__(signal.Signals(signum).name)

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name


def _raise(signum: int, frame: FrameType | None) -> None:
    for other in ABORT_SIGNALS:  # a second signal must not interrupt the clean-up of the first
        signal.signal(other, signal.SIG_IGN)
    raise Interrupted(signum)


@contextmanager
def abort_on_signals() -> Iterator[None]:
    """Turn SIGTERM and SIGHUP into :class:`Interrupted` (main thread only; restored afterwards)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in ABORT_SIGNALS}
    for s in ABORT_SIGNALS:
        signal.signal(s, _raise)
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def abort_message(exc: KeyboardInterrupt) -> tuple[str, int]:
    """The one line printed for an interrupted command, and its exit status (128 + signal)."""
    if isinstance(exc, Interrupted):
        what, code = f"received {exc.name}", 128 + exc.signum
    else:
        what, code = "interrupted (Ctrl-C)", 128 + int(signal.SIGINT)
    return f"Aborted: {what}; the output being written was discarded and its temporary files removed", code


def one_line(text: str) -> str:
    return " ".join(str(text).split())


def _show(message: Warning | str, category: type[Warning], filename: str, lineno: int,
          file: TextIO | None = None, line: str | None = None) -> None:
    click.echo(f"Warning: {one_line(str(message))}", err=True)


@contextmanager
def clean_warnings() -> Iterator[None]:
    """Print each warning as one ``Warning: ...`` line on stderr (no file:line, no source line)."""
    with warnings.catch_warnings():
        shown: Any = _show
        warnings.showwarning = shown
        yield
