"""Typed parameter schemas: one frozen dataclass per method, described by :func:`param` fields.

A method's parameters are a frozen dataclass whose fields are declared with :func:`param`, which
records the one-line help, the allowed range or choices, and whether a value may be given per task::

    @dataclass(frozen=True)
    class TiesParams:
        k: PerTask = param(20.0, "percent of each task vector kept by the trim", low=0, high=100,
                           low_open=True, per_task=True)
        lam: float = param(1.0, "scaling coefficient lambda", name="lambda")

The same schema validates CLI ``-p key=value`` strings, recipe values and Python keyword arguments
(:func:`parse_params`), feeds ``dptmerge methods show`` (:func:`describe`) and the output metadata
(:func:`params_to_json`). An unknown or misspelled key is a :class:`ParameterError` naming the known
ones; it is raised before any file is opened.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, TypeVar

from mergekit_dpt.errors import ParameterError, format_names, split_items

PerTask = float | tuple[float, ...]
"""A float given once for every task, or one value per task (expanded to a tuple by parse_params)."""

P = TypeVar("P")
_META = "mergekit_dpt.param"
_TRUE = {"true", "1", "yes", "on"}
_FALSE = {"false", "0", "no", "off"}


@dataclass(frozen=True)
class ParamInfo:
    """What a schema says about one parameter."""

    name: str  # the user-facing name (``lambda`` for the field ``lam``)
    field: str  # the dataclass field
    kind: str  # "float" | "int" | "bool" | "str"
    default: Any
    help: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple[str, ...] | None = None
    per_task: bool = False

    def range_text(self) -> str:
        """``(0, 100]``, ``one of: mean, sum``, or '' when unconstrained."""
        if self.choices:
            return "one of: " + ", ".join(self.choices)
        if self.low is None and self.high is None:
            return ""
        lo = "-inf" if self.low is None else _num(self.low)
        hi = "inf" if self.high is None else _num(self.high)
        left = "(" if self.low_open or self.low is None else "["
        right = ")" if self.high_open or self.high is None else "]"
        return f"{left}{lo}, {hi}{right}"


def _num(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else repr(value)


def param(
    default: Any,
    help: str,
    *,
    name: str | None = None,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    choices: Sequence[str] | None = None,
    per_task: bool = False,
) -> Any:
    """A dataclass field carrying the schema of one parameter (see the module docstring)."""
    meta = {"name": name, "help": help, "low": low, "high": high, "low_open": low_open,
            "high_open": high_open, "choices": tuple(choices) if choices else None, "per_task": per_task}
    return dataclasses.field(default=default, metadata={_META: meta})


def schema(cls: type) -> list[ParamInfo]:
    """The parameters of a params dataclass, in declaration order."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    hints = typing.get_type_hints(cls)
    infos = []
    for f in dataclasses.fields(cls):
        meta = f.metadata.get(_META)
        if meta is None:
            raise TypeError(f"{cls.__name__}.{f.name} must be declared with mergekit_dpt.merge.params.param()")
        infos.append(ParamInfo(
            name=meta["name"] or f.name, field=f.name, kind=_kind(hints[f.name], meta["per_task"]),
            default=f.default, help=meta["help"], low=meta["low"], high=meta["high"],
            low_open=meta["low_open"], high_open=meta["high_open"], choices=meta["choices"],
            per_task=meta["per_task"],
        ))
    return infos


def _kind(hint: Any, per_task: bool) -> str:
    if per_task:
        return "float"
    for kind, tp in (("bool", bool), ("int", int), ("float", float), ("str", str)):
        if hint is tp:
            return kind
    raise TypeError(f"unsupported parameter type {hint!r} (use float, int, bool, str or PerTask)")


def parse_params(cls: type[P], raw: Mapping[str, Any], num_tasks: int, method: str = "") -> P:
    """An instance of ``cls`` from user values (strings from the CLI, or Python values).

    Keys are user-facing names (``lambda``) or field names (``lam``); per-task values (a list, a tuple
    or ``"20,10"``) must have one entry or ``num_tasks`` entries and come out as a tuple of
    ``num_tasks`` floats.
    """
    infos = schema(cls)
    by_key = {info.name: info for info in infos} | {info.field: info for info in infos}
    where = f"method {method!r}" if method else cls.__name__
    unknown = sorted(k for k in raw if k not in by_key)
    if unknown:
        raise ParameterError(
            f"{where} has no parameter {format_names(unknown)}; its parameters are: "
            f"{', '.join(info.name for info in infos) or '(none)'} (see 'dptmerge methods show {method}')"
        )
    values: dict[str, Any] = {}
    for key, value in raw.items():
        info = by_key[key]
        if info.field in values:
            raise ParameterError(f"{where}: parameter {info.name!r} is given twice")
        values[info.field] = _coerce(info, value, num_tasks, where)
    for info in infos:
        if info.per_task and info.field not in values:
            values[info.field] = _coerce(info, info.default, num_tasks, where)
    try:
        return cls(**values)
    except ParameterError:
        raise
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"{where}: {exc}") from exc


def _coerce(info: ParamInfo, value: Any, num_tasks: int, where: str) -> Any:
    if info.per_task:
        items = _split(value, info.name)
        if len(items) not in (1, num_tasks):
            raise ParameterError(
                f"{where}: parameter {info.name!r} takes one value or one per task ({num_tasks}), got {len(items)}"
            )
        floats = [_scalar(info, item, where) for item in items]
        return tuple(floats * num_tasks if len(floats) == 1 else floats)
    return _scalar(info, value, where)


def _split(value: Any, name: str) -> list[Any]:
    if isinstance(value, str):
        return split_items(value, f"parameter {name!r}")
    if isinstance(value, (list, tuple)):
        return list(value)
    return [value]


def _scalar(info: ParamInfo, value: Any, where: str) -> Any:
    bad = f"{where}: parameter {info.name!r} must be {_article(info)}, got {value!r}"
    if info.kind == "bool":
        return _to_bool(value, bad)
    if info.kind == "str":
        if not isinstance(value, str):
            raise ParameterError(bad)
        if info.choices and value not in info.choices:
            raise ParameterError(f"{where}: parameter {info.name!r} must be one of {', '.join(info.choices)}, "
                                 f"got {value!r}")
        return value
    number = _to_number(value, info.kind, bad)
    _check_range(info, number, where)
    return number


def _article(info: ParamInfo) -> str:
    return {"bool": "true or false", "str": "a string", "int": "an integer", "float": "a number"}[info.kind]


def _to_bool(value: Any, bad: str) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.strip().lower() in _TRUE | _FALSE:
        return value.strip().lower() in _TRUE
    raise ParameterError(bad)


def _to_number(value: Any, kind: str, bad: str) -> float | int:
    if isinstance(value, bool):
        raise ParameterError(bad)
    try:
        if kind == "int":
            if isinstance(value, float) and not value.is_integer():
                raise ValueError
            return int(value)
        number = float(value)
    except (TypeError, ValueError):
        raise ParameterError(bad) from None
    if not math.isfinite(number):
        raise ParameterError(bad)
    return number


def _check_range(info: ParamInfo, number: float, where: str) -> None:
    exact = Fraction(str(number))
    too_low = info.low is not None and (exact <= Fraction(str(info.low)) if info.low_open
                                        else exact < Fraction(str(info.low)))
    too_high = info.high is not None and (exact >= Fraction(str(info.high)) if info.high_open
                                          else exact > Fraction(str(info.high)))
    if too_low or too_high:
        raise ParameterError(f"{where}: parameter {info.name!r} = {number:g} is outside {info.range_text()}")


def defaults(cls: type[P], num_tasks: int = 1) -> P:
    """The default parameters (per-task values expanded to ``num_tasks``)."""
    return parse_params(cls, {}, num_tasks)


def params_to_json(params: Any) -> dict[str, Any]:
    """``{user-facing name: value}`` for metadata and ``--json`` summaries."""
    out: dict[str, Any] = {}
    for info in schema(type(params)):
        value = getattr(params, info.field)
        out[info.name] = list(value) if isinstance(value, tuple) else value
    return out


def describe(cls: type) -> list[dict[str, Any]]:
    """Rows for ``dptmerge methods show``: name, type, default, range, help."""
    rows = []
    for info in schema(cls):
        rows.append({
            "name": info.name,
            "type": info.kind + (" (one or one per task)" if info.per_task else ""),
            "default": info.default,
            "range": info.range_text(),
            "help": info.help,
        })
    return rows


def per_task(value: PerTask, num_tasks: int) -> tuple[float, ...]:
    """A per-task parameter as a tuple of ``num_tasks`` floats."""
    if isinstance(value, tuple):
        if len(value) != num_tasks:
            raise ParameterError(f"expected {num_tasks} per-task values, got {len(value)}")
        return value
    return (float(value),) * num_tasks


def task_value(value: PerTask, task: int) -> float:
    """Task ``task``'s value of a per-task parameter."""
    return float(value[task]) if isinstance(value, tuple) else float(value)


@dataclass(frozen=True)
class NoParams:
    """A method without parameters."""
