"""The checks every input goes through, one message each: tensor names, shapes, the
``--include``/``--exclude`` regexes, NaN/Inf values and DPT mask files.

``merge``, ``analyze`` and ``extract`` (and their Python twins) all call these, so the same mistake
gets the same message whichever command meets it. Each message names the file and the tensor and
says what to do next.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import torch

from mergekit_dpt.errors import (
    KeyMismatchError,
    NonFiniteError,
    ParameterError,
    ShapeMismatchError,
    format_names,
)

ALLOW_MISSING = "Pass --allow-missing to use only the shared tensors."
MASK_DTYPES = (torch.bool, torch.uint8)

__all__ = [
    "ALLOW_MISSING",
    "MASK_DTYPES",
    "all_finite",
    "check_choice",
    "check_finite",
    "check_keys",
    "check_mask_file",
    "check_shape",
    "compile_filters",
    "filter_keys",
]


def check_choice(value: object, choices: Iterable[object], option: str) -> None:
    """ParameterError when ``value`` (of ``option``, e.g. "--dtype") is not one of ``choices``."""
    known = list(choices)
    if value not in known:
        raise ParameterError(f"unknown {option} {value!r}; choose one of {', '.join(str(c) for c in known)}")


def check_keys(
    reference: Iterable[str], other: Iterable[str], ref_label: str, other_label: str, *, remedy: str = ALLOW_MISSING
) -> None:
    """KeyMismatchError listing what ``other`` lacks and holds extra, relative to ``reference``."""
    ref, oth = set(reference), set(other)
    if ref == oth:
        return
    missing = sorted(ref - oth)
    unexpected = sorted(oth - ref)
    parts = []
    if missing:
        parts.append(f"missing from {other_label}: {format_names(missing)}")
    if unexpected:
        parts.append(f"not in {ref_label}: {format_names(unexpected)}")
    raise KeyMismatchError(
        f"tensor names differ between {ref_label} and {other_label}; " + "; ".join(parts) + f". {remedy}",
        missing,
        unexpected,
    )


def check_shape(key: str, shape: Sequence[int], ref_shape: Sequence[int], label: str, ref_label: str) -> None:
    """ShapeMismatchError when tensor ``key`` has ``shape`` in ``label`` but ``ref_shape`` in ``ref_label``."""
    if tuple(shape) != tuple(ref_shape):
        raise ShapeMismatchError(
            f"tensor {key!r} has shape {list(shape)} in {label} but {list(ref_shape)} in {ref_label}; "
            "the inputs must come from one architecture"
        )


def compile_filters(include: str | None, exclude: str | None) -> Callable[[str], bool]:
    """A predicate: the name matches ``include`` (if given) and not ``exclude`` (``re.search``).

    An invalid regex is a ParameterError naming the option, before any file is read.
    """
    inc = _compile(include, "--include")
    exc = _compile(exclude, "--exclude")
    return lambda key: (inc is None or inc.search(key) is not None) and not (exc and exc.search(key))


def _compile(pattern: str | None, option: str) -> re.Pattern[str] | None:
    if not pattern:
        return None
    try:
        return re.compile(pattern)
    except re.error as err:
        raise ParameterError(f"invalid {option} regex {pattern!r}: {err}; fix the pattern (Python re syntax)") from None


def filter_keys(keys: Sequence[str], include: str | None, exclude: str | None, *, require: bool = True) -> list[str]:
    """Keys matching ``include`` and not ``exclude``; with ``require``, none left is a ParameterError."""
    keep = compile_filters(include, exclude)
    out = [k for k in keys if keep(k)]
    if require and not out:
        raise ParameterError(f"no tensor is left after --include {include!r} / --exclude {exclude!r}; "
                             "loosen the patterns")
    return out


def all_finite(values: torch.Tensor) -> bool:
    """No NaN and no Inf in ``values`` (one sum in the common case)."""
    if values.numel() == 0:
        return True
    if math.isfinite(float(values.sum())):
        return True
    return bool(torch.isfinite(values).all())  # the sum may overflow on finite values


def check_finite(name: str, values: torch.Tensor, label: str, *, culprit: str | None = None) -> None:
    """NonFiniteError naming the tensor and file when ``values`` holds NaN or Inf.

    ``label``: where ``values`` come from (a file, a task vector); ``culprit``: the file that holds the
    bad values when it is not ``label`` (a base under a fine-tune's difference).
    """
    if all_finite(values):
        return
    nan = int(torch.isnan(values).sum())
    inf = int(torch.isinf(values).sum())
    where = label if culprit is None or culprit == label else f"{culprit} (seen in the task vector of {label})"
    raise NonFiniteError(
        f"tensor {name!r} of {where} holds {nan} NaN and {inf} Inf values; fix or re-export the checkpoint, "
        "or pass --allow-nonfinite to use them anyway (they count as the largest magnitudes)"
    )


def check_mask_file(
    store: Any,
    label: str,
    keys: Iterable[str],
    shapes: Mapping[str, tuple[int, ...]],
    base_keys: Iterable[str],
    complete: bool,
) -> None:
    """Refuse a mask file with tensors the base lacks, wrong dtypes or shapes, or unexplained gaps.

    ``store``: the mask file (``keys()``, ``dtype()``, ``shape()``); ``keys``: the parameters it must
    cover; ``complete``: absent tensors mean empty masks.
    """
    names = set(store.keys())
    foreign = sorted(names - set(base_keys))
    if foreign:
        raise KeyMismatchError(f"mask file {label} holds tensors the base lacks: {format_names(foreign)}; "
                               "is it the mask of another model?", unexpected=foreign)
    gaps = sorted(k for k in keys if k not in names)
    if gaps and not complete:
        raise KeyMismatchError(
            f"mask file {label} has no tensor {format_names(gaps)}; a mask file must hold every merged "
            "parameter, or say '\"complete\": true' in its metadata so that absent tensors mean an empty mask",
            missing=gaps,
        )
    for key in sorted(names & set(shapes)):
        dtype = store.dtype(key)
        if dtype not in MASK_DTYPES:
            raise ParameterError(f"mask {key!r} in {label} has dtype {dtype}; masks are bool or uint8 "
                                 "(write it with 'dptmerge' or convert it)")
        check_shape(key, store.shape(key), shapes[key], f"mask file {label}", "the parameter")
