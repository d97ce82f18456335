"""What a merge method is: :class:`MethodSpec` (registered in :mod:`mergekit_dpt.merge.registry`).

A method is a name, a typed parameter dataclass (:mod:`.params`), and small functions on plain tensors:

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
``cpu_only=True`` declares that ``combine`` builds CPU tensors of its own (``torch.tensor(...)``
without a device): with ``--device cuda`` the engine then hands it CPU tensors and moves the result
back. Every built-in method computes on the device of its inputs (``cpu_only=False``, the default).
This module imports no method: the methods import it, the registry imports both.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge.params import schema
from mergekit_dpt.merge.stats import NO_REQUEST, Request

if TYPE_CHECKING:
    from mergekit_dpt.merge.context import TaskTensor, TensorStats

_NAME = re.compile(r"^[a-z][a-z0-9_]*$")

Combine = Callable[[torch.Tensor | None, Sequence[torch.Tensor], tuple[float, ...], Any, "TensorStats"], torch.Tensor]
Prepare = Callable[[torch.Tensor, "TaskTensor", Any], torch.Tensor]
Stats = Callable[[Any, int], "Request"]
Check = Callable[[Any, tuple[float, ...]], "str | None"]
SignDependent = Callable[[Sequence[torch.Tensor], tuple[float, ...], Any, torch.Tensor], torch.Tensor]
NEEDS = ("masks", "material_masks")  # what a check may say the parameters need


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
    check: Check | None = None  # (params, weights): ParameterError for a bad combination, else what is
    #   needed: "masks" (every task needs a --mask), "material_masks" (DPT materials bring their own), None
    elementwise: bool = False  # True: combine treats coordinates independently (the engine may slice)
    cpu_only: bool = False  # True: combine needs CPU tensors (with --device cuda the engine moves its
    #   inputs to the CPU and its result back); False: it computes on whatever device its inputs are on
    sign_dependent: SignDependent | None = None  # (trimmed deltas, weights, params, elected) -> bool mask of the
    #   entries whose combine reads stats.majority_sign (an elementwise method asking for the majority
    #   sign): with it the engine collects the sign during the merge pass instead of a pass of its own;
    #   elected = sign(sum_t w_t delta_t) of the chunk (0 where the sum is 0), which the fold computes anyway

    def request(self, params: Any, num_tasks: int) -> Request:
        return self.stats(params, num_tasks) if self.stats is not None else NO_REQUEST

    def needs(self, params: Any, weights: tuple[float, ...]) -> str | None:
        """Run the method's check; what the parameters need ("masks", "material_masks" or None)."""
        need = self.check(params, weights) if self.check is not None else None
        if need is not None and need not in NEEDS:
            raise ParameterError(f"method {self.name!r}: its check returned {need!r}; expected one of {NEEDS} or None")
        return need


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
