"""Byte sizes as people write them: ``"500MB"``, ``"2GiB"``, ``"1024"``."""

from __future__ import annotations

import re
from decimal import Decimal, InvalidOperation

from mergekit_dpt.errors import ParameterError

_UNITS: dict[str, int] = {
    "": 1,
    "b": 1,
    "kb": 10**3,
    "mb": 10**6,
    "gb": 10**9,
    "tb": 10**12,
    "kib": 2**10,
    "mib": 2**20,
    "gib": 2**30,
    "tib": 2**40,
}
_SIZE = re.compile(r"^\s*(?P<number>\d+(?:\.\d+)?)\s*(?P<unit>[a-z]*)\s*$", re.IGNORECASE)


def parse_size(text: str | int) -> int:
    """A positive size in bytes from ``"500MB"`` (decimal), ``"2GiB"`` (binary) or ``"1024"`` (bytes).

    Units are case-insensitive (B, KB, MB, GB, TB, KiB, MiB, GiB, TiB); spaces around the number and
    unit are allowed; a fraction is accepted when the result is a whole number of bytes
    (``"1.5GB"``). An ``int`` is returned unchanged if positive. Anything else raises
    :class:`~mergekit_dpt.errors.ParameterError`.
    """
    if isinstance(text, bool) or not isinstance(text, (int, str)):
        raise ParameterError(f"size must be a string such as '500MB' or an int, not {type(text).__name__}")
    if isinstance(text, int):
        return _positive(text, str(text))
    match = _SIZE.match(text)
    unit = match.group("unit").lower() if match else ""
    if match is None or unit not in _UNITS:
        raise ParameterError(
            f"cannot read size {text!r}: write a number with an optional unit, e.g. '500MB', '2GB' "
            "(powers of 1000) or '500MiB', '2GiB' (powers of 1024), or plain bytes '1048576'"
        )
    try:
        value = Decimal(match.group("number")) * _UNITS[unit]
    except InvalidOperation as exc:  # pragma: no cover - the regex only admits valid decimals
        raise ParameterError(f"cannot read size {text!r}") from exc
    if value != value.to_integral_value():
        raise ParameterError(f"size {text!r} is not a whole number of bytes")
    return _positive(int(value), text)


def _positive(value: int, text: str) -> int:
    if value <= 0:
        raise ParameterError(f"size {text!r} must be positive")
    return value


def format_size(nbytes: int) -> str:
    """A short human-readable size (``"1.5 GB"``), decimal units, for messages."""
    value = float(nbytes)
    for unit in ("B", "KB", "MB", "GB"):
        if value < 1000:
            return f"{value:.0f} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1000
    return f"{value:.1f} TB"
