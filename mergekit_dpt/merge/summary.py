"""What a written merge did: :class:`MergeSummary` (also the ``--json`` output of ``dptmerge merge``)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class MergeSummary:
    """What a written merge did (also the ``--json`` output)."""

    method: str
    parameters: dict[str, Any]
    output: list[str]
    tensors_merged: int
    tensors_copied: int
    num_params: int
    seconds: float
    statistics: dict[str, Any]
    skipped: list[str]
    left_out: dict[str, list[str]]
    nonfinite: dict[str, dict[str, Any]]

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


def timer() -> float:
    return time.perf_counter()
