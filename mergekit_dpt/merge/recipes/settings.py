"""mergekit parameter settings: scalars, gradients (lists spread over the layers) and filters.

A setting is one of

* a scalar (number, true/false, string): the same everywhere;
* a **gradient**, a list of numbers: at the relative depth ``t`` in [0, 1] of a layer, with
  ``x = t (n - 1)`` over the n anchors, ``i = int(x)`` (truncation) and ``f = x - i``, the value is
  ``(1 - f) a[i] + f a[min(i + 1, n - 1)]``; a list holding a bool or a string picks ``a[int(t (n - 1))]``;
* a **filter list** of ``{filter: NAME, value: V}`` entries (V a scalar or a gradient; a single
  mapping is a one-entry list): the first
  entry whose ``filter`` is a substring of the tensor name (or is missing or ``*``) gives the value;
  when none matches, the setting gives nothing and the next level (slice, then top level, then the
  method's default) decides.

Inside a slice, layer ``idx`` of ``n`` has ``t = idx / (n - 1)`` (``t = 1`` for a one-layer slice);
tensors outside the numbered layers (embeddings, final norm, head) have ``t = 0``. These are
mergekit 0.1.5's rules (``mergekit/config.py`` ``evaluate_setting``, ``mergekit/plan.py``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from mergekit_dpt.errors import ParameterError

Scalar = float | int | bool | str


def _is_scalar(value: Any) -> bool:
    return isinstance(value, (float, int, bool, str))


def _is_number(value: Any) -> bool:
    return isinstance(value, (float, int)) and not isinstance(value, bool)


def check_setting(value: Any, where: str) -> None:
    """Refuse a setting mergekit would not evaluate (an error naming ``where``)."""
    if _is_scalar(value):
        return
    if isinstance(value, Mapping):
        value = [value]  # one {filter, value} entry, as mergekit 0.1.5 reads it
    if not isinstance(value, list) or not value:
        raise ParameterError(f"{where} must be a number, true/false, a list of numbers (a gradient) or a list "
                             f"of {{filter, value}} entries, got {value!r}")
    if all(_is_scalar(e) for e in value):
        return
    for i, entry in enumerate(value):
        here = f"{where}[{i}]"
        if not isinstance(entry, Mapping):
            raise ParameterError(f"{here}: a filter list holds only {{filter: NAME, value: V}} entries")
        extra = sorted(str(k) for k in entry if k not in ("filter", "value"))
        if extra:
            raise ParameterError(f"{here}: unsupported key(s) {', '.join(extra)} (a filter entry has 'filter' "
                                 f"and 'value'; mergekit matches 'filter' as a substring of the tensor name)")
        if "value" not in entry:
            raise ParameterError(f"{here} needs a 'value'")
        if entry.get("filter") is not None and not isinstance(entry["filter"], str):
            raise ParameterError(f"{here}.filter must be a string")
        inner = entry["value"]
        if not (_is_scalar(inner) or (isinstance(inner, list) and inner and all(_is_number(e) for e in inner))):
            raise ParameterError(f"{here}.value must be a number or a gradient (a list of numbers), got {inner!r}")


def evaluate(value: Any, tensor: str, t: float) -> Scalar | None:
    """The value of a (checked) setting for tensor ``tensor`` at relative depth ``t``; None: no filter matched."""
    if _is_scalar(value):
        return value
    if isinstance(value, Mapping):
        value = [value]
    if all(_is_number(e) for e in value):
        scaled = t * (len(value) - 1)
        i0 = int(scaled)
        i1 = min(len(value) - 1, i0 + 1)
        frac = scaled - i0
        return (1 - frac) * value[i0] + frac * value[i1]
    if all(_is_scalar(e) for e in value):
        return value[int(t * (len(value) - 1))]
    for entry in value:
        name = entry.get("filter")
        if name is None or name == "*" or (tensor and name in tensor):
            return evaluate(entry["value"], tensor, t)
    return None


def varies(value: Any) -> bool:
    """True when the setting is a gradient or a filter list (its value depends on the tensor)."""
    return not _is_scalar(value)


def depth(index: int, count: int) -> float:
    """mergekit's ``t`` of layer ``index`` of a slice of ``count`` layers."""
    return index / (count - 1) if count > 1 else 1.0
