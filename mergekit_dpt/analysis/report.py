"""The analysis report as plain data (the CLI renders it as a table, JSON or a plot)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


def percent_of(part: int, whole: int) -> float:
    return 100.0 * part / whole if whole else 0.0


@dataclass(frozen=True)
class GroupCounts:
    """The paper's four categories in one layer group at one K (two tasks: A-only, B-only, ...)."""

    name: str
    num_params: int
    only: dict[str, int]  # coordinates active in exactly this one task
    conflict: int  # active in two or more tasks
    inactive: int  # active in none

    @property
    def union(self) -> int:
        return self.num_params - self.inactive

    @property
    def overlap_percent(self) -> float:
        return percent_of(self.conflict, self.union)

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "num_params": self.num_params,
            "only": dict(self.only),
            "conflict": self.conflict,
            "inactive": self.inactive,
            "union": self.union,
            "overlap_percent": self.overlap_percent,
        }


@dataclass(frozen=True)
class PairCounts:
    """Two tasks' masks at one K: intersection, union, and sign agreement inside the intersection."""

    a: str
    b: str
    intersection: int
    union: int
    same_sign: int

    @property
    def overlap_percent(self) -> float:
        return percent_of(self.intersection, self.union)

    @property
    def sign_agreement(self) -> float | None:
        return self.same_sign / self.intersection if self.intersection else None

    def to_json(self) -> dict[str, Any]:
        return {
            "a": self.a,
            "b": self.b,
            "intersection": self.intersection,
            "union": self.union,
            "overlap_percent": self.overlap_percent,
            "same_sign": self.same_sign,
            "sign_agreement": self.sign_agreement,
        }


@dataclass(frozen=True)
class KResult:
    """Everything measured at one mask ratio K."""

    k: float  # percent
    active: dict[str, int]
    conflict: int  # coordinates active in two or more tasks
    union: int  # coordinates active in at least one task (the paper's D)
    groups: list[GroupCounts]
    pairs: list[PairCounts]
    thresholds: dict[str, float | None]  # per task (global scope), else None

    @property
    def overlap_percent(self) -> float:
        """Overlap(K) = 100 * |claimed by two or more| / |claimed by at least one| (IoU for two tasks)."""
        return percent_of(self.conflict, self.union)

    def to_json(self) -> dict[str, Any]:
        return {
            "k": self.k,
            "overlap_percent": self.overlap_percent,
            "active": dict(self.active),
            "conflict": self.conflict,
            "union": self.union,
            "thresholds": dict(self.thresholds),
            "groups": [g.to_json() for g in self.groups],
            "pairs": [p.to_json() for p in self.pairs],
        }


@dataclass(frozen=True)
class AnalysisReport:
    """Skill-conflict analysis of two or more task vectors over a K sweep."""

    tasks: list[str]
    num_params: int
    scope: str
    rule: str
    group_source: str  # "user", "metadata" or "auto"
    group_order: list[str]
    results: list[KResult]
    cosine: list[list[float | None]]  # task x task cosine similarity of the vectors
    norms: dict[str, float]
    skipped: list[str] = field(default_factory=list)  # tensors left out by --allow-missing
    inputs: list[str] = field(default_factory=list)
    zeros_active: bool = False  # whether coordinates left at exactly zero can be active

    def result(self, k: float) -> KResult:
        for r in self.results:
            if r.k == k:
                return r
        raise KeyError(f"K = {k} was not analysed; analysed: {[r.k for r in self.results]}")

    def overlap_curve(self) -> list[tuple[float, float]]:
        return [(r.k, r.overlap_percent) for r in self.results]

    def to_json(self) -> dict[str, Any]:
        return {
            "tasks": list(self.tasks),
            "num_params": self.num_params,
            "scope": self.scope,
            "rule": self.rule,
            "zeros_active": self.zeros_active,
            "group_source": self.group_source,
            "group_order": list(self.group_order),
            "inputs": list(self.inputs),
            "skipped": list(self.skipped),
            "cosine": self.cosine,
            "norms": dict(self.norms),
            "results": [r.to_json() for r in self.results],
        }
