"""The DPT paper's study end to end: ``dptmerge demo`` (simulator) and ``benchmarks/reproduce.py`` (ETH/UCY).

* :class:`StudyConfig` — every size and hyper-parameter, per mode (``quick``, ``default``, ``eth_ucy``);
* :func:`run_study` — pretraining, fine-tunes, DPT, merges with and without DPT, JR, Ensemble,
  PCGrad / CAGrad, evaluation and the skill-conflict analysis, for one data set and seed;
* :class:`StudyResult`, :func:`aggregate` — results as data (JSON both ways), mean ± std over runs;
* :mod:`.render` (rich and markdown tables, best per metric in bold), :mod:`.figures` (matplotlib),
  :mod:`.sweeps` (allocation, K, growth, forced overlap, Both Merged, auto K / auto allocation),
  :mod:`.claims` (the paper's claims checked against the numbers).
"""

from __future__ import annotations

from mergekit_dpt.study.config import MODES, StudyConfig
from mergekit_dpt.study.ensemble import Ensemble
from mergekit_dpt.study.progress import Reporter
from mergekit_dpt.study.results import MethodResult, Row, StudyResult, aggregate
from mergekit_dpt.study.run import run_study
from mergekit_dpt.study.stages import Workspace, make_spec

__all__ = [
    "MODES",
    "Ensemble",
    "MethodResult",
    "Reporter",
    "Row",
    "StudyConfig",
    "StudyResult",
    "Workspace",
    "aggregate",
    "make_spec",
    "run_study",
]
