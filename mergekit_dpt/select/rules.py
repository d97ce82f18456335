"""How many coordinates a top-K% selection keeps, and what happens at ties.

Let d be the number of eligible coordinates of the scope and K the percentage. The requested count
is ``k = floor(d * K / 100)``, computed in exact decimal arithmetic (``K = 0.1`` of ``d = 1000`` is
exactly 1, never 0.99999). Sorting the magnitudes in descending order, ``a_1 >= a_2 >= ... >= a_d``:

=================  =====================================================  ==================================
rule               kept coordinates                                       used by
=================  =====================================================  ==================================
``exact_count``    exactly k: everything > a_k, then the coordinates      default; PEFT / mergekit
                   equal to a_k in position order (earliest first)
``exact_ge``       ``|x| >= a_k`` (all ties at the threshold kept)        the DPT paper, MergeBench L&S,
                                                                          T-Switch
``strict_gt``      ``|x| > a_k`` (ties at the threshold dropped)          Localize-and-Stitch
``ties_reference`` ``|x| >= a_{k+1}``: the (d-k)-th smallest, k+1 kept    TIES repository, FusionBench
                   when values are distinct; ``k >= d`` keeps everything
=================  =====================================================  ==================================

``k = 0`` keeps nothing, except under ``ties_reference``, which then keeps the entries equal to the
maximum (as the reference code does). Position order is the order of the tensors given to the
selector, then the flat (row-major) index inside each tensor. NaN counts as larger than +Inf, as in a
sort (the analysis and merge commands refuse non-finite inputs unless asked to allow them).
"""

from __future__ import annotations

import enum
import math
from fractions import Fraction

from mergekit_dpt.errors import ParameterError


class TieRule(str, enum.Enum):
    """The top-k semantics of merge-methods.md §1.4."""

    EXACT_COUNT = "exact_count"
    EXACT_GE = "exact_ge"
    STRICT_GT = "strict_gt"
    TIES_REFERENCE = "ties_reference"

    @classmethod
    def parse(cls, value: str | TieRule) -> TieRule:
        """``TieRule`` from its name, with an error listing the known ones."""
        if isinstance(value, TieRule):
            return value
        try:
            return cls(value)
        except ValueError:
            known = ", ".join(r.value for r in cls)
            raise ParameterError(f"unknown tie rule {value!r}; known rules: {known}") from None


def check_percent(percent: float, what: str = "K") -> Fraction:
    """``percent`` as an exact fraction, or ParameterError when it is outside (0, 100]."""
    if isinstance(percent, bool) or not isinstance(percent, (int, float, Fraction)):
        raise ParameterError(f"{what} must be a number of percent in (0, 100], got {percent!r}")
    if isinstance(percent, float) and not math.isfinite(percent):
        raise ParameterError(f"{what} = {percent} is outside (0, 100]; give a percentage such as 1 or 10")
    exact = Fraction(percent) if isinstance(percent, (int, Fraction)) else Fraction(str(percent))
    if not 0 < exact <= 100:
        raise ParameterError(f"{what} = {percent} is outside (0, 100]; give a percentage such as 1 or 10")
    return exact


def keep_count(n: int, percent: float) -> int:
    """``floor(n * percent / 100)`` in exact arithmetic."""
    exact = check_percent(percent)
    return int(n * exact // 100)


def requested_rank(k: int, n: int, rule: TieRule) -> int | None:
    """The rank r (1 = largest) whose magnitude is the rule's threshold; None when no threshold.

    ``None`` means the selection is decided without one: nothing kept (``k = 0``, or an empty scope)
    or, for ``ties_reference`` with ``k >= n``, everything kept.
    """
    if n <= 0:
        return None
    if rule is TieRule.TIES_REFERENCE:
        return None if k >= n else k + 1
    if k <= 0:
        return None
    return min(k, n)
