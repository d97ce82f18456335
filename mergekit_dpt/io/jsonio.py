"""Strict JSON for safetensors headers and index files: UTF-8, no duplicate keys, bounded nesting.

``json.loads`` recurses once per nesting level, so a hostile header of 200,000 ``[`` would exhaust
the interpreter's recursion limit. :func:`nesting_exceeds` measures the nesting outside strings with
a few C-level passes over the bytes before anything is decoded; ``RecursionError`` is still caught
as a backstop. A valid header nests 3 levels deep, an index file 3.
"""

from __future__ import annotations

import gc
import json
import re
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from mergekit_dpt.errors import CheckpointError

MAX_DEPTH = 64
_NOT_STRUCTURAL = bytes(b for b in range(256) if b not in b'"[]{}')
_STRING = re.compile(rb'"[^"]*"')


def nesting_exceeds(raw: bytes, limit: int = MAX_DEPTH) -> bool:
    """Whether the brackets of ``raw`` outside JSON strings nest too deep: always when deeper than
    ``2 * limit``, never when at most ``limit`` deep.

    Escaped backslashes and quotes are dropped, then every byte but quotes and brackets, then whole
    strings; each pass that deletes the ``[]`` and ``{}`` pairs then peels one or two levels. Linear
    in ``len(raw)`` per pass, with copies no larger than ``raw``. Unbalanced brackets that do not
    nest deep give ``False``: ``json.loads`` reports those precisely.
    """
    text = raw.replace(b"\\\\", b"").replace(b'\\"', b"").translate(None, _NOT_STRUCTURAL)
    text = text.replace(b'""', b"")  # empty strings, and adjacent strings merged: classification is kept
    if b'"' in text:
        text = _STRING.sub(b"", text)
    for _ in range(limit):
        shorter = text.replace(b"[]", b"").replace(b"{}", b"")
        if len(shorter) == len(text):
            break
        text = shorter
    # pairs left after `limit` passes, or (unbalanced) more openers in a row than `limit`: the parser
    # would descend that deep before meeting a mismatched closer or the end
    return b"[]" in text or b"{}" in text or len(text) - len(text.lstrip(b"[{")) > limit


def load_json(raw: bytes, what: str, hook: Callable[[list[tuple[str, Any]]], Any] | None = None) -> Any:
    """The document in ``raw``; :class:`CheckpointError` ``"{what} (reason); copy ..."`` for anything invalid.

    ``what`` names the file and says it is corrupt, e.g. ``"/m/x.safetensors has a corrupt safetensors header"``.
    ``hook``: the ``object_pairs_hook`` (default :func:`unique_keys`); it must refuse duplicate keys too.
    """
    if nesting_exceeds(raw):
        raise _corrupt(what, f"its JSON nests more than {MAX_DEPTH} levels deep")
    try:
        return json.loads(raw.decode("utf-8"), object_pairs_hook=hook or unique_keys)
    except UnicodeDecodeError as exc:
        raise _corrupt(what, f"byte {exc.start} is not UTF-8") from None
    except RecursionError:  # pragma: no cover - nesting_exceeds refuses what could get here
        raise _corrupt(what, f"its JSON nests more than {MAX_DEPTH} levels deep") from None
    except ValueError as exc:  # json.JSONDecodeError, or a duplicate key from unique_keys
        raise _corrupt(what, str(exc)) from None


def unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """``object_pairs_hook`` refusing a key that occurs twice in one object (the dict is built in C)."""
    result = dict(pairs)
    if len(result) < len(pairs):
        seen: set[str] = set()
        for key, _ in pairs:
            if key in seen:
                raise ValueError(f"duplicate key {key!r}")
            seen.add(key)
    return result


def _corrupt(what: str, reason: str) -> CheckpointError:
    return CheckpointError(f"{what} ({reason}); copy or download the file again")


@contextmanager
def paused_gc() -> Iterator[None]:
    """No cyclic garbage collection inside (JSON builds no cycles); the previous state is restored."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()
