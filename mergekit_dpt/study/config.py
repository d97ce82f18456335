"""The study's settings: one frozen dataclass, with sizes per mode (``quick``, ``default``, ``eth_ucy``).

Every number the pipeline uses lives here, so a run is fully described by ``StudyConfig.to_dict()``
(written into every result). ``StudyConfig.for_mode(name, **changes)`` gives a mode's sizes with some
fields replaced; unknown fields and out-of-range values are errors that name the field.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from mergekit_dpt.errors import ParameterError, reject_unknown
from mergekit_dpt.motion.losses import FORECASTER_TERMS
from mergekit_dpt.motion.model import PRESETS

MODES = ("quick", "default", "eth_ucy")


@dataclass(frozen=True)
class StudyConfig:
    mode: str = "default"  # one of MODES (only names the sizes; every field can be replaced)
    model: str = "tiny"  # motion model preset: tiny (44k parameters), small (0.9M), paper (3.2M)
    # data ------------------------------------------------------------------------------------------
    data: str = "synthetic"  # data spec: synthetic (the built-in simulator) or eth_ucy:PATH
    sim: str = "robot"  # synthetic: the simulator preset (motion.data.simulator.PRESETS); "social": the earlier one
    n_samples: int = 5000  # synthetic: samples over all splits (80 / 10 / 10)
    n_test: int = 2000  # synthetic: a test set of this many samples from separate episodes (0: the 10% split)
    stride: int = 1  # eth_ucy: train/val windows start every `stride` steps
    test_stride: int = 1  # evaluate every test_stride-th test sample (1 = the whole test split)
    max_neighbours: int = 8  # neighbour slots per sample (nearest kept)
    batch_size: int = 64
    # joint game-theoretic pretraining (shared by every method) -------------------------------------
    pretrain_epochs: int = 6
    pretrain_lr: float = 1e-3
    lambda_col: float = 0.1  # lambda_col of the planner's regret (and of the plan fine-tune)
    forecaster_term: str = "none"  # paper | adversarial | cooperative | none (motion.losses); "none" chosen
    #   on evidence: the printed (paper) term makes the pretrained forecaster worse than constant velocity on
    #   ETH/UCY (benchmarks/results/README.md); the CLI keeps "paper" as its default
    forecaster_lambda: float | None = None  # weight of the forecaster's term (None: lambda_col)
    # fine-tunes, DPT, joint training ---------------------------------------------------------------
    finetune_epochs: int = 3  # plain plan / pred fine-tunes: at most this many epochs (constant lr)
    select_on_val: bool = True  # fine-tunes and DPT materials: keep the epoch with the best validation score
    #   on their own task, or the pretrained weights if none beats them (TrainConfig.early_stopping)
    finetune_patience: int = 2  # fine-tunes stop after this many epochs without validation progress (0: never)
    finetune_lr: float = 1e-3  # also PCGrad / CAGrad (chosen on the validation split, see the results README)
    dpt_epochs: int = 3  # DPT: growth + frozen epochs together
    dpt_lr: float = 1e-3  # both copies, as the fine-tunes (the paper: 5e-6 / 2e-6 over 100 epochs)
    allocation: str = "50:50"  # plan:pred share of the encoder, or auto
    growth: str = "1:1"  # growth:frozen steps
    forced_overlap: float = 0.0  # share of each new allocation drawn from the other task's mask
    mtl_epochs: int = 3  # PCGrad / CAGrad joint training from the pretrained model
    jr_epochs: int = 1  # joint reasoning after DPT + SM
    jr_lr: float = 3e-4
    # merges ----------------------------------------------------------------------------------------
    ta_lambda: float = 1.0  # Task Arithmetic
    ties_k: float = 20.0  # TIES trim (%)
    sm_k: float = 1.0  # Sparse Merging mask ratio K (%), the paper's headline
    ls_k: float = 5.0  # Localize-and-Stitch sparsity (%)
    tswitch_drop: float = 0.6  # T-Switch drop ratio
    # analysis --------------------------------------------------------------------------------------
    analysis_k: tuple[float, ...] = (1.0, 2.0, 5.0, 10.0, 20.0, 25.0, 40.0, 50.0)
    group_k: tuple[float, ...] = (10.0, 50.0)  # the layer-group bars
    seed: int = 0  # seeds the fine-tunes, DPT, joint training and JR (pretraining: pretrain_seed)
    pretrain_seed: int = 0

    def __post_init__(self) -> None:
        _check(self.mode in MODES, "mode", self.mode, f"one of {MODES}")
        _check(self.model in PRESETS, "model", self.model, f"one of {sorted(PRESETS)}")
        _check(self.forecaster_term in FORECASTER_TERMS, "forecaster_term", self.forecaster_term,
               f"one of {FORECASTER_TERMS}")
        for name in ("n_samples", "stride", "test_stride", "batch_size", "pretrain_epochs", "finetune_epochs",
                     "dpt_epochs", "mtl_epochs", "jr_epochs"):
            _check(isinstance(getattr(self, name), int) and getattr(self, name) >= 1, name, getattr(self, name),
                   "an integer >= 1")
        from mergekit_dpt.motion.data.simulator import PRESETS as SIM_PRESETS

        _check(self.sim in SIM_PRESETS, "sim", self.sim, f"one of {sorted(SIM_PRESETS)}")
        _check(isinstance(self.finetune_patience, int) and self.finetune_patience >= 0, "finetune_patience",
               self.finetune_patience, "an integer >= 0")
        _check(self.n_samples >= 100, "n_samples", self.n_samples, ">= 100")
        _check(isinstance(self.n_test, int) and self.n_test >= 0, "n_test", self.n_test, "an integer >= 0")
        _check(self.max_neighbours >= 1, "max_neighbours", self.max_neighbours, ">= 1")
        for name in ("pretrain_lr", "finetune_lr", "dpt_lr", "jr_lr", "ta_lambda"):
            _check(getattr(self, name) > 0, name, getattr(self, name), "> 0")
        for name in ("ties_k", "sm_k", "ls_k"):
            _check(0 < getattr(self, name) <= 100, name, getattr(self, name), "a percentage in (0, 100]")
        _check(0 <= self.tswitch_drop < 1, "tswitch_drop", self.tswitch_drop, "in [0, 1)")
        _check(0 <= self.forced_overlap < 1, "forced_overlap", self.forced_overlap, "in [0, 1)")
        _check(self.lambda_col >= 0, "lambda_col", self.lambda_col, ">= 0")
        _check(self.forecaster_lambda is None or self.forecaster_lambda >= 0, "forecaster_lambda",
               self.forecaster_lambda, ">= 0 or None")
        _check(self.dpt_epochs >= 2, "dpt_epochs", self.dpt_epochs, ">= 2 (growth and frozen phases)")
        for name in ("analysis_k", "group_k"):
            ks = getattr(self, name)
            _check(bool(ks) and all(0 < k <= 100 for k in ks), name, ks, "percentages in (0, 100]")
        _check(all(k in self.analysis_k for k in self.group_k), "group_k", self.group_k, "a subset of analysis_k")
        _check(self.data == "synthetic" or self.data.startswith("eth_ucy:"), "data", self.data,
               "'synthetic' or 'eth_ucy:PATH'")
        from mergekit_dpt.motion.dpt_stage import parse_growth, parse_ratio

        parse_ratio(self.allocation)
        parse_growth(self.growth)

    @classmethod
    def for_mode(cls, mode: str, **changes: Any) -> StudyConfig:
        """The sizes of ``mode`` with ``changes`` applied (an unknown field raises ParameterError)."""
        if mode not in MODE_SIZES:
            raise ParameterError(f"unknown study mode {mode!r}; choose one of {MODES}")
        return cls.from_dict({**MODE_SIZES[mode], "mode": mode, **changes})

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> StudyConfig:
        reject_unknown(raw, (f.name for f in fields(cls)), "StudyConfig field(s)")
        values = dict(raw)
        for name in ("analysis_k", "group_k"):
            if name in values:
                values[name] = tuple(float(k) for k in values[name])
        return cls(**values)

    def with_changes(self, **changes: Any) -> StudyConfig:
        return StudyConfig.from_dict({**self.to_dict(), **changes})

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["analysis_k"], out["group_k"] = list(self.analysis_k), list(self.group_k)
        return out

    def game(self) -> Any:
        """The pretraining objective (:class:`mergekit_dpt.motion.GameLoss`)."""
        from mergekit_dpt.motion.losses import GameLoss

        return GameLoss(lam=self.lambda_col, forecaster_term=self.forecaster_term,
                        forecaster_lam=self.forecaster_lambda)

    def describe_game(self) -> str:
        lam_f = self.lambda_col if self.forecaster_lambda is None else self.forecaster_lambda
        term = "none (pure ADE)" if self.forecaster_term == "none" else f"{self.forecaster_term}, lambda {lam_f:g}"
        return f"planner ADE + {self.lambda_col:g} regret; forecaster ADE + term {term}"


def _check(ok: bool, name: str, value: Any, expected: str) -> None:
    if not ok:
        raise ParameterError(f"StudyConfig.{name} = {value!r}: expected {expected}")


# Sizes measured on 2 shared CPU cores (torch threads = 1); see benchmarks/results/README.md.
MODE_SIZES: dict[str, dict[str, Any]] = {
    # quick: the recipe chosen on the validation split (issue 17, addendum 4): a 1-epoch joint pretraining,
    # then fine-tunes (and DPT, same budget) of at most 3 epochs at 1e-3 that keep their best validation
    # epoch; batch 16 in every stage (4x the optimiser steps of batch 64 for about the same time)
    "quick": {"n_samples": 1500, "n_test": 500, "batch_size": 16, "pretrain_epochs": 1, "finetune_epochs": 3,
              "dpt_epochs": 3, "finetune_lr": 1e-3, "dpt_lr": 1e-3, "mtl_epochs": 1, "jr_epochs": 1,
              "analysis_k": (1.0, 10.0, 25.0, 50.0)},
    "default": {"batch_size": 16, "pretrain_epochs": 1, "finetune_lr": 1e-3, "dpt_lr": 1e-3},  # quick's recipe
    "eth_ucy": {"stride": 4, "test_stride": 1, "pretrain_epochs": 8, "finetune_epochs": 4, "dpt_epochs": 4,
                "mtl_epochs": 4, "finetune_lr": 1e-4, "dpt_lr": 1e-4, "jr_lr": 3e-5},
}

