"""The one registry of merge methods, and the plugin entry-point group ``mergekit_dpt.methods``.

A method is a :class:`MethodSpec`: a name, a typed parameter dataclass (:mod:`.params`), and small
functions on plain tensors:

* ``combine(base, deltas, weights, params, stats) -> merged delta`` of one tensor: ``base`` is
  theta_0 (or None), ``deltas`` one task vector per task (already restricted to its DPT mask,
  prepared, and trimmed to its top-K selection when the method asked for one), ``stats`` a
  :class:`.context.TensorStats`. The engine adds theta_0, casts and writes the result;
* ``stats(params, num_tasks) -> Request`` (optional): the whole-model statistics the engine
  computes in streaming passes (a global top-K selection per task, the TIES majority sign);
* ``prepare(delta, task, params) -> delta`` (optional): one task's delta of one tensor, e.g.
  DARE's random drop or T-Switch's binarisation; runs before any statistic sees the delta.

``elementwise=True`` promises that ``combine`` treats every coordinate on its own; the engine may
then call it on flat slices of the tensors to bound its memory (a slice gives exactly the entries
the whole tensor would). Otherwise ``combine`` gets whole tensors in the parameter's shape.

Third-party packages add methods without touching this code::

    # pyproject.toml of the plugin
    [project.entry-points."mergekit_dpt.methods"]
    my_method = "my_package.merging:MY_METHOD"     # a MethodSpec, or a callable returning one

Plugins are imported only when their name is asked for; a plugin whose name is taken is refused.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from importlib import metadata
from typing import TYPE_CHECKING, Any

import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge.params import schema
from mergekit_dpt.merge.stats import NO_REQUEST, Request

if TYPE_CHECKING:
    from mergekit_dpt.merge.context import TaskTensor, TensorStats

ENTRY_POINT_GROUP = "mergekit_dpt.methods"
_NAME = re.compile(r"^[a-z][a-z0-9_]*$")

Combine = Callable[[torch.Tensor | None, Sequence[torch.Tensor], tuple[float, ...], Any, "TensorStats"], torch.Tensor]
Prepare = Callable[[torch.Tensor, "TaskTensor", Any], torch.Tensor]
Stats = Callable[[Any, int], "Request"]
Validate = Callable[[Any, tuple[float, ...]], None]


@dataclass(frozen=True)
class MethodSpec:
    """A registered merge method (see the module docstring)."""

    name: str
    summary: str  # one line, shown by ``dptmerge methods list``
    reference: str  # paper and reference code
    params: type  # a frozen dataclass declared with params.param()
    combine: Combine
    prepare: Prepare | None = None
    stats: Stats | None = None
    needs_base: bool = True  # False: without --base the first input serves as the reference point
    uses_seed: bool = False
    validate: Validate | None = None  # cross-parameter checks, given the task weights
    requires_masks: Callable[[Any], bool] | None = None  # True: every task needs a --mask
    material_masks: Callable[[Any], bool] | None = None  # True: DPT materials bring their <task>.mask file
    elementwise: bool = False  # True: combine treats coordinates independently (the engine may slice)

    def request(self, params: Any, num_tasks: int) -> Request:
        return self.stats(params, num_tasks) if self.stats is not None else NO_REQUEST


def check_spec(spec: object, where: str = "") -> MethodSpec:
    """``spec`` if it is a well-formed MethodSpec, else ParameterError saying what is wrong."""
    label = where or repr(spec)
    if not isinstance(spec, MethodSpec):
        raise ParameterError(f"{label} is a {type(spec).__name__}, not a mergekit_dpt.merge.MethodSpec")
    if not _NAME.match(spec.name):
        raise ParameterError(f"{label}: method name {spec.name!r} must be lower-case letters, digits and '_'")
    try:
        schema(spec.params)
    except TypeError as exc:
        raise ParameterError(f"{label}: invalid parameter schema: {exc}") from exc
    if not callable(spec.combine):
        raise ParameterError(f"{label}: combine must be callable")
    return spec


class Registry:
    """Method names -> specs; built-ins first, plugins (entry points) loaded on first use."""

    def __init__(self, specs: Iterable[MethodSpec] = (), plugins: Iterable[metadata.EntryPoint] = ()) -> None:
        self._specs: dict[str, MethodSpec] = {}
        self._pending: dict[str, metadata.EntryPoint] = {}
        for spec in specs:
            self.register(spec)
        for ep in plugins:
            if ep.name in self._specs or ep.name in self._pending:
                raise ParameterError(
                    f"the plugin entry point {ep.name!r} ({ep.value}) uses a method name that is already "
                    f"registered; rename it in the plugin's [project.entry-points.\"{ENTRY_POINT_GROUP}\"]"
                )
            self._pending[ep.name] = ep

    def register(self, spec: MethodSpec) -> MethodSpec:
        """Add a method; a name that is already taken is refused."""
        check_spec(spec)
        if spec.name in self._specs or spec.name in self._pending:
            raise ParameterError(f"a merge method named {spec.name!r} is already registered; choose another name")
        self._specs[spec.name] = spec
        return spec

    def names(self) -> list[str]:
        return sorted([*self._specs, *self._pending])

    def __contains__(self, name: object) -> bool:
        return name in self._specs or name in self._pending

    def get(self, name: str) -> MethodSpec:
        """The spec of ``name``; unknown names raise ParameterError listing the known ones."""
        if name in self._specs:
            return self._specs[name]
        if name in self._pending:
            return self._load(name)
        raise ParameterError(
            f"unknown merge method {name!r}; known methods: {', '.join(self.names())} "
            f"(see 'dptmerge methods list')"
        )

    def specs(self) -> list[MethodSpec]:
        return [self.get(name) for name in self.names()]

    def _load(self, name: str) -> MethodSpec:
        ep = self._pending[name]
        where = f"plugin {name!r} ({ep.value})"
        try:
            loaded = ep.load()
            spec = loaded() if callable(loaded) and not isinstance(loaded, MethodSpec) else loaded
        except Exception as exc:  # a broken plugin must not look like a missing method
            raise ParameterError(f"{where} failed to load: {type(exc).__name__}: {exc}") from exc
        spec = check_spec(spec, where)
        if spec.name != name:
            raise ParameterError(f"{where} provides a method named {spec.name!r}; the names must agree")
        del self._pending[name]
        self._specs[name] = spec
        return spec


def plugin_entry_points() -> list[metadata.EntryPoint]:
    """The installed ``mergekit_dpt.methods`` entry points."""
    return list(metadata.entry_points(group=ENTRY_POINT_GROUP))


@functools.cache
def default_registry() -> Registry:
    """The process-wide registry: the built-in methods plus the installed plugins."""
    from mergekit_dpt.merge.methods import builtin_methods

    return Registry(builtin_methods(), plugin_entry_points())


def get_method(name: str | MethodSpec) -> MethodSpec:
    """A spec by name from the default registry (a spec is passed through, checked)."""
    if isinstance(name, MethodSpec):
        return check_spec(name)
    if not isinstance(name, str):
        raise ParameterError(f"a merge method is a name or a MethodSpec, got {type(name).__name__}")
    return default_registry().get(name)


def register(spec: MethodSpec) -> MethodSpec:
    """Register a method in the default registry at run time (plugins use entry points instead)."""
    return default_registry().register(spec)


def method_names() -> list[str]:
    return default_registry().names()
