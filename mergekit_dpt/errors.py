"""One exception hierarchy for the whole toolkit.

Every error a user can cause derives from :class:`MergekitDPTError`; the CLI prints its message as
``Error: ...`` on stderr and exits with status 1. Subclasses also derive from the built-in exception a
Python caller would expect (``ValueError``, ``KeyError``, ``OSError``) so that ``except ValueError``
keeps working. Messages name the file and the tensor involved and say what to do next.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence


class MergekitDPTError(Exception):
    """Base class of every user-facing error (CLI exit status 1)."""


class CheckpointError(MergekitDPTError, ValueError):
    """A file is missing, is no checkpoint, is truncated or corrupt, or cannot be read safely."""


class UnsafeCheckpointError(CheckpointError):
    """A pickle holds code (a pickled ``nn.Module`` or a crafted object) and is refused."""


class KeyMismatchError(MergekitDPTError, KeyError):
    """Two checkpoints (or task vectors) do not hold the same tensor names."""

    def __init__(
        self,
        message: str,
        missing: Iterable[str] = (),
        unexpected: Iterable[str] = (),
    ) -> None:
        self.missing: tuple[str, ...] = tuple(missing)
        self.unexpected: tuple[str, ...] = tuple(unexpected)
        super().__init__(message)

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class ShapeMismatchError(MergekitDPTError, ValueError):
    """A tensor has different shapes in two inputs."""


class NonFiniteError(MergekitDPTError, ValueError):
    """A tensor holds NaN or Inf."""


class BaseMismatchError(MergekitDPTError, ValueError):
    """A task vector was extracted against another base than the one given."""


class ParameterError(MergekitDPTError, ValueError):
    """An unknown method or parameter, or a value outside its allowed range."""


class OutputError(MergekitDPTError, OSError):
    """The output cannot be written (it would overwrite an input, the disk is full, ...)."""


class DataError(MergekitDPTError, ValueError):
    """A motion data set is missing or malformed."""


def format_names(names: Sequence[str], limit: int = 8) -> str:
    """Render a list of names for an error message, eliding the tail of long lists."""
    shown = ", ".join(repr(n) for n in names[:limit])
    rest = len(names) - limit
    return f"{shown} (and {rest} more)" if rest > 0 else shown


def split_items(text: str, option: str) -> list[str]:
    """``"1,10,25"`` -> its items, stripped; an empty item (``"1,,10"``, a trailing comma) is an error."""
    items = [item.strip() for item in text.split(",")]
    if any(not item for item in items):
        raise ParameterError(f"{option} has an empty item in {text!r}; separate the values with single commas")
    return items


def reject_unknown(given: Iterable[str], known: Iterable[str], what: str) -> None:
    """Raise :class:`ParameterError` naming the ``given`` names not in ``known`` (``what``: e.g. "StudyConfig
    field(s)"), with the known ones listed."""
    names = sorted(set(known))
    unknown = sorted(set(given) - set(names))
    if unknown:
        raise ParameterError(f"unknown {what} {unknown}; known: {names}")
