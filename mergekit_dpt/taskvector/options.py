"""The input options shared by ``merge``, ``analyze`` and ``extract`` (and their Python twins).

One dataclass, one set of names: the CLI flags (``mergekit_dpt.cli.common.input_options``) and the
keyword arguments of :func:`mergekit_dpt.merge`, :func:`mergekit_dpt.analysis.analyze` and
:func:`mergekit_dpt.taskvector.extract.extract` are spelled the same.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from mergekit_dpt.checks import compile_filters
from mergekit_dpt.errors import ParameterError


@dataclass(frozen=True)
class InputOptions:
    """How a command reads its inputs. The regexes are checked when the object is built."""

    base: str | os.PathLike[str] | Mapping[str, Any] | None = None  # theta_0; inputs are fine-tunes of it
    names: Sequence[str] | None = None  # task names (default: the file stems)
    include: str | None = None  # only tensors whose name matches (re.search)
    exclude: str | None = None  # leave out tensors whose name matches
    allow_missing: bool = False  # use only the shared tensors; the others are named and recorded
    allow_nonfinite: bool = False  # accept NaN/Inf values instead of refusing them
    task_vectors: bool = False  # inputs without our metadata are task vectors, not fine-tunes
    dtype: str | None = None  # output dtype (merge, extract); None: the command's default
    progress: Callable[..., None] | None = None  # progress callback (the CLI draws a bar)

    def __post_init__(self) -> None:
        compile_filters(self.include, self.exclude)  # a bad regex is refused before any file opens

    def replace(self, **changes: Any) -> InputOptions:
        return dataclasses.replace(self, **changes)

    def overlay(self, other: InputOptions) -> InputOptions:
        """These options with every field that ``other`` sets (differs from the default) taken from it."""
        return self.replace(**_set_fields(other))

    def reading(self) -> dict[str, Any]:
        """The keyword arguments of :func:`mergekit_dpt.taskvector.loading.load_inputs`."""
        return {"base": self.base, "names": self.names, "task_vectors": self.task_vectors,
                "allow_missing": self.allow_missing, "include": self.include, "exclude": self.exclude}


FIELDS = tuple(f.name for f in dataclasses.fields(InputOptions))
_DEFAULTS = InputOptions()


def _set_fields(options: InputOptions) -> dict[str, Any]:
    return {name: getattr(options, name) for name in FIELDS if getattr(options, name) != getattr(_DEFAULTS, name)}


def _same(a: object, b: object) -> bool:
    return a is b or (not isinstance(a, Mapping) and a == b)  # state dicts are compared by identity


def resolve(options: InputOptions | None, **given: Any) -> InputOptions:
    """The options of a Python twin (``merge``, ``analyze``, ``extract``): ``options`` together with the
    keyword arguments given beside it. A field set both ways to different values is a ParameterError."""
    explicit = InputOptions(**given)
    if options is None:
        return explicit
    if not isinstance(options, InputOptions):
        raise ParameterError(f"options must be an InputOptions, got {type(options).__name__}")
    set_both = _set_fields(options).keys() & _set_fields(explicit).keys()
    clash = sorted(n for n in set_both if not _same(getattr(options, n), getattr(explicit, n)))
    if clash:
        raise ParameterError(f"{', '.join(clash)} given both in options= and as a keyword argument, with "
                             "different values; give each once")
    return options.overlay(explicit)

__all__ = ["FIELDS", "InputOptions", "resolve"]
