"""The one registry of merge methods, and the plugin entry-point group ``mergekit_dpt.methods``.

A method is a :class:`~mergekit_dpt.merge.spec.MethodSpec` (see :mod:`.spec`). Third-party packages
add methods without touching this code::

    # pyproject.toml of the plugin
    [project.entry-points."mergekit_dpt.methods"]
    my_method = "my_package.merging:MY_METHOD"     # a MethodSpec, or a callable returning one

Plugins are imported only when their name is asked for; a plugin whose name is taken is refused.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable
from importlib import metadata

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge.spec import Check, Combine, MethodSpec, Prepare, Stats, check_spec

ENTRY_POINT_GROUP = "mergekit_dpt.methods"

__all__ = ["ENTRY_POINT_GROUP", "Check", "Combine", "MethodSpec", "Prepare", "Registry", "Stats", "check_spec",
           "default_registry", "get_method", "method_names", "register"]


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
