"""The study's results as plain data: one :class:`StudyResult` per (data, seed) run, JSON both ways,
and :func:`aggregate` (mean and standard deviation of every metric over runs, by method name).

JSON schema (``schema`` = 1)::

    {"schema": 1, "config": {...StudyConfig...}, "data": "synthetic:n=...", "seed": 0,
     "methods": [{"name": "DPT + SM", "kind": "method", "dpt": true,
                  "metrics": {"plan_ade": ..., "plan_fde": ..., "collision_rate": ..., "gt_collision_rate": ...,
                              "miss_rate": ..., "pred_ade": ..., "pred_fde": ..., "n_samples": ..., ...},
                  "detail": {"method": "sparse", "k": 1.0}}, ...],
     "overlap": {"plain": <AnalysisReport JSON>, "dpt": <...>, "dpt_count_zeros": <...>},
     "dpt": {<DPTSummary JSON>}, "timings": {"stage": seconds}, "wall_seconds": ..., "machine": {...},
     "extras": {"encoder_cosine": {"plain": ..., "dpt": ...}, "kept": {"plan": "...", "pred": "..."}}}
"""

from __future__ import annotations

import math
import os
import platform
import statistics
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from mergekit_dpt.errors import ParameterError

SCHEMA_VERSION = 1
METRICS = ("plan_ade", "collision_rate", "plan_fde", "miss_rate", "pred_ade", "pred_fde")  # the paper's order
LABELS = {"plan_ade": "plan ADE", "collision_rate": "Col", "plan_fde": "FDE", "miss_rate": "MR",
          "pred_ade": "pred ADE", "pred_fde": "pred FDE", "gt_collision_rate": "GT Col"}
KINDS = ("reference", "method")  # references (CV, pretrained, single-task models) are never bolded


@dataclass(frozen=True)
class MethodResult:
    name: str
    kind: str  # one of KINDS
    dpt: bool  # built from DPT materials
    metrics: dict[str, float]  # MotionMetrics.to_dict()
    detail: dict[str, Any] = field(default_factory=dict)  # method and parameters

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ParameterError(f"method kind {self.kind!r}; expected one of {KINDS}")
        missing = [m for m in (*METRICS, "gt_collision_rate") if m not in self.metrics]
        if missing:
            raise ParameterError(f"method {self.name!r} lacks metrics {missing}")


@dataclass
class StudyResult:
    config: dict[str, Any]
    data: str
    seed: int
    methods: list[MethodResult]
    overlap: dict[str, dict[str, Any]] = field(default_factory=dict)
    dpt: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    wall_seconds: float = 0.0
    machine: dict[str, Any] = field(default_factory=dict)
    schema: int = SCHEMA_VERSION
    extras: dict[str, Any] = field(default_factory=dict)  # encoder cosines, which epochs were kept (issue 17)

    def method(self, name: str) -> MethodResult:
        for m in self.methods:
            if m.name == name:
                return m
        raise KeyError(f"no method {name!r}; have {[m.name for m in self.methods]}")

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, raw: dict[str, Any]) -> StudyResult:
        if raw.get("schema") != SCHEMA_VERSION:
            raise ParameterError(f"results schema {raw.get('schema')!r}; this version reads {SCHEMA_VERSION}")
        values = dict(raw)
        values["methods"] = [MethodResult(**m) for m in raw["methods"]]
        return cls(**values)


def machine_info() -> dict[str, Any]:
    import torch

    return {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "torch_threads": torch.get_num_threads(), "torch": torch.__version__, "python": platform.python_version(),
            "load_avg_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}


@dataclass(frozen=True)
class Row:
    """One table row: the mean (and std over ``n`` runs, None for one run) of every metric."""

    name: str
    kind: str
    dpt: bool
    mean: dict[str, float]
    std: dict[str, float] | None
    n: int

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def aggregate(runs: Sequence[StudyResult], names: Sequence[str] | None = None) -> list[Row]:
    """Rows by method name over ``runs`` (e.g. seeds), in ``names`` order (default: the first run's)."""
    if not runs:
        raise ParameterError("nothing to aggregate")
    order = list(names) if names is not None else [m.name for m in runs[0].methods]
    rows = []
    for name in order:
        found = [m for r in runs for m in r.methods if m.name == name]
        if not found:
            continue
        keys = [*METRICS, "gt_collision_rate"]
        values = {k: [float(m.metrics[k]) for m in found] for k in keys}
        mean = {k: statistics.fmean(v) for k, v in values.items()}
        std = {k: statistics.stdev(v) if len(v) > 1 else 0.0 for k, v in values.items()} if len(found) > 1 else None
        rows.append(Row(name, found[0].kind, found[0].dpt, mean, std, len(found)))
    return rows


def best_values(rows: Sequence[Row]) -> dict[str, float]:
    """The lowest mean of every metric among rows of kind ``method`` (all rows if there are none)."""
    pool = [r for r in rows if r.kind == "method"] or list(rows)
    return {k: min(r.mean[k] for r in pool) for k in METRICS if pool}


def is_best(row: Row, metric: str, best: dict[str, float]) -> bool:
    return row.kind == "method" and metric in best and math.isclose(row.mean[metric], best[metric], rel_tol=1e-12)
