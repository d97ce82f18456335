"""Which parameters DPT allocates (the *scope*) and what happens to the trainable ones outside it.

* The scope is a regex (``re.search`` on the parameter name), a predicate ``name -> bool``, or None for
  every floating parameter. Only parameters that require grad in the given model take part; frozen
  ones (``requires_grad=False``) and non-floating ones are never trained.
* Names are the canonical names of ``model.named_parameters()`` (a tied weight counts once). Position
  order, which breaks ties in the top-K selection, is the lexicographic order of these names, the order
  in which checkpoint files list their tensors.
* :class:`Outside` says what happens to the trainable floating parameters outside the scope, such as a
  task's own head: ``own`` (default) trains them in every copy with that copy's task loss, unmasked;
  ``freeze`` keeps them at Theta_0 in every copy; ``shared`` makes them one tensor shared by every copy
  and updated by every task's step in the step's order (each task with its own optimizer state), like
  alternating joint training. With ``shared`` every material holds the same final values there, so a
  merge that sums task vectors counts that change once per task.
"""

from __future__ import annotations

import enum
import re
from collections.abc import Callable
from dataclasses import dataclass

from torch import nn

from mergekit_dpt.errors import ParameterError

ScopeSpec = str | re.Pattern[str] | Callable[[str], bool] | None


class Outside(str, enum.Enum):
    """Policy for trainable parameters outside the DPT scope."""

    OWN = "own"
    FREEZE = "freeze"
    SHARED = "shared"

    @classmethod
    def parse(cls, value: str | Outside) -> Outside:
        if isinstance(value, Outside):
            return value
        try:
            return cls(value)
        except ValueError:
            known = ", ".join(o.value for o in cls)
            raise ParameterError(f"unknown outside-scope policy {value!r}; choose one of {known}") from None


def scope_predicate(scope: ScopeSpec) -> Callable[[str], bool]:
    """The scope as a predicate on parameter names."""
    if scope is None:
        return lambda name: True
    if isinstance(scope, (str, re.Pattern)):
        try:
            pattern = re.compile(scope)
        except re.error as exc:
            raise ParameterError(f"scope {scope!r} is not a valid regex: {exc}") from None
        return lambda name: pattern.search(name) is not None
    if callable(scope):
        return scope
    raise ParameterError(f"scope must be a regex, a predicate on parameter names or None, got {scope!r}")


def describe_scope(scope: ScopeSpec) -> str:
    """A JSON-friendly description for run metadata."""
    if scope is None:
        return "all floating parameters"
    if isinstance(scope, re.Pattern):
        return scope.pattern
    if isinstance(scope, str):
        return scope
    return getattr(scope, "__name__", "predicate")


@dataclass(frozen=True)
class ParamPlan:
    """The parameters of a model sorted into the scope, the trainable rest, and the fixed rest."""

    scoped: tuple[str, ...]  # allocated by DPT, in position order
    outside: tuple[str, ...]  # trainable floating parameters outside the scope
    fixed: tuple[str, ...]  # never trained: requires_grad=False or not floating
    aliases: dict[str, tuple[str, ...]]  # canonical name -> every state_dict name of that tensor


def plan_params(model: nn.Module, scope: ScopeSpec) -> ParamPlan:
    """Sort ``model``'s parameters; raises ParameterError when the scope holds no coordinate."""
    keep = scope_predicate(scope)
    canonical: dict[int, str] = {}
    aliases: dict[str, list[str]] = {}
    for name, param in model.named_parameters(remove_duplicate=False):
        first = canonical.setdefault(id(param), name)
        aliases.setdefault(first, []).append(name)
    params = dict(model.named_parameters())
    scoped, outside, fixed = [], [], []
    for name in sorted(params):
        param = params[name]
        if not (param.requires_grad and param.is_floating_point()):
            fixed.append(name)
        elif keep(name):
            scoped.append(name)
        else:
            outside.append(name)
    if not scoped or sum(params[n].numel() for n in scoped) == 0:
        trainable = [n for n in sorted(params) if n not in fixed]
        raise ParameterError(
            f"the DPT scope {describe_scope(scope)!r} matches no trainable floating parameter; "
            f"trainable parameters are: {trainable[:8]}{' ...' if len(trainable) > 8 else ''}"
        )
    multi = {k: tuple(v) for k, v in aliases.items() if len(v) > 1}
    return ParamPlan(tuple(scoped), tuple(outside), tuple(fixed), multi)
