"""``--k auto``: pick the mask ratio K of a top-K method by scoring candidate merges on validation data.

The DPT paper sweeps K for Sparse Merging by hand ({1, 2, 5, 10, 20, 40}%) and names the adaptive
choice of K as future work. :func:`choose_k` merges once per candidate K (in memory), hands each merged
state dict to a user score (lower is better: a validation loss or error), and returns the best K with
every score, so the choice is auditable. Ties go to the smaller K (the sparser merge).

A score is any ``callable(state_dict) -> float``. On the command line ``--score MODULE:FUNCTION``
imports one; ``--score NAME[:OPTION]`` builds a scorer registered in the entry-point group
``mergekit_dpt.scorers``: ``--score motion`` (registered by this package) is the bundled motion
model's validation error (:func:`mergekit_dpt.motion.scoring.merge_scorer`).
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from mergekit_dpt.errors import ParameterError, split_items
from mergekit_dpt.merge.api import merge
from mergekit_dpt.merge.reading import BaseLike, InputLike
from mergekit_dpt.merge.registry import MethodSpec, get_method
from mergekit_dpt.select import check_percent

Score = Callable[[Mapping[str, torch.Tensor]], float]
DEFAULT_CANDIDATES = (1.0, 2.0, 5.0, 10.0, 20.0, 40.0)  # the paper's K sweep


@dataclass(frozen=True)
class AutoK:
    """The chosen K and the validation score of every candidate."""

    best: float
    scores: dict[float, float]

    def to_json(self) -> dict[str, Any]:
        return {"best": self.best, "scores": {str(k): v for k, v in self.scores.items()}}


def parse_candidates(text: str | Sequence[float] | None) -> tuple[float, ...]:
    if text is None:
        return DEFAULT_CANDIDATES
    try:
        values = [float(v) for v in (split_items(text, "--k-candidates") if isinstance(text, str) else text)]
    except ValueError:
        raise ParameterError(f"--k-candidates expects comma-separated percentages, got {text!r}") from None
    if not values:
        raise ParameterError("--k-candidates needs at least one percentage")
    for v in values:
        check_percent(v, "a candidate K")
    return tuple(sorted(set(values)))


def choose_k(
    method: str | MethodSpec,
    base: BaseLike | None,
    inputs: Sequence[InputLike],
    score: Score,
    candidates: Sequence[float] | str | None = None,
    **options: Any,
) -> AutoK:
    """Merge with every candidate K, score each merged state dict, return the best (lowest score)."""
    spec = get_method(method)
    if "k" not in {f.name for f in _fields(spec)}:
        raise ParameterError(f"method {spec.name!r} has no mask ratio K; --k auto needs a top-K method")
    if "k" in options:
        raise ParameterError("give either k or --k auto with candidates, not both")
    scores: dict[float, float] = {}
    for k in parse_candidates(candidates):
        merged = merge(spec, base, inputs, k=k, **options).to_dict()
        value = float(score(merged))
        if not math.isfinite(value):
            raise ParameterError(f"the score of the merge at K = {k:g}% is {value}; a score must be finite")
        scores[k] = value
    best = min(scores, key=lambda k: (scores[k], k))
    return AutoK(best, scores)


def _fields(spec: MethodSpec) -> Sequence[Any]:
    import dataclasses

    return dataclasses.fields(spec.params)


SCORER_GROUP = "mergekit_dpt.scorers"


def load_score(text: str, base: Any = None, inputs: Sequence[Any] = ()) -> Score:
    """A score from ``NAME[:OPTION]`` (a scorer registered in the entry-point group
    ``mergekit_dpt.scorers``: a factory ``(base, inputs, option) -> score``; the package registers
    ``motion``) or ``MODULE:FUNCTION``. Merging never imports a scorer's package until it is named."""
    from importlib import metadata

    name, _, option = text.partition(":")
    registered = {ep.name: ep for ep in metadata.entry_points(group=SCORER_GROUP)}
    if name in registered:
        return registered[name].load()(base, inputs, option)
    module_name, sep, attr = text.partition(":")
    if not sep or not module_name or not attr:
        names = ", ".join(sorted(registered)) or "none"
        raise ParameterError(f"--score expects MODULE:FUNCTION or a registered scorer ({names}), got {text!r}")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ParameterError(f"--score {text}: cannot import {module_name!r}: {exc}") from None
    fn = getattr(module, attr, None)
    if not callable(fn):
        raise ParameterError(f"--score {text}: {module_name}.{attr} is not a callable(state_dict) -> float")
    return fn
