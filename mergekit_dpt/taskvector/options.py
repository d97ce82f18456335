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

    def reading(self) -> dict[str, Any]:
        """The keyword arguments of :func:`mergekit_dpt.taskvector.loading.load_inputs`."""
        return {"base": self.base, "names": self.names, "task_vectors": self.task_vectors,
                "allow_missing": self.allow_missing, "include": self.include, "exclude": self.exclude}


FIELDS = tuple(f.name for f in dataclasses.fields(InputOptions))

__all__ = ["FIELDS", "InputOptions"]
