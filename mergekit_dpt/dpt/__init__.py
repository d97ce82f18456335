"""Disjoint Parameter Training (DPT) for any ``nn.Module``: the trainer adapter and its companions.

* :class:`DPTTrainer` — Algorithm 1 of the DPT paper: N task copies, disjoint masks grown from gradient
  magnitudes, updates confined to each mask; materials and mask files for analysis and merging. One
  step of Algorithm 1 is :func:`mergekit_dpt.dpt.step.dpt_step`, to read beside the paper.
* :func:`joint_reasoning` — fine-tune only the coordinates no given mask covers (the paper's JR stage).
* :mod:`mergekit_dpt.dpt.mtl` — PCGrad and CAGrad gradient combiners for joint multi-task training.
* ``DPTTrainer(..., sharding="fsdp")`` / :class:`FSDP` — task copies sharded by FSDP2 under ``torchrun``,
  with the exact top-K of one process (:mod:`mergekit_dpt.dpt.sharding`).
* Mask files: :func:`save_mask_file`, :func:`load_mask_file` (format in :mod:`mergekit_dpt.dpt.masks`).
* Every loop takes one optimiser factory, ``optimizer(params, name)`` (:mod:`mergekit_dpt.dpt.optim`).
"""

from __future__ import annotations

from mergekit_dpt.dpt.allocation import Order, Schedule
from mergekit_dpt.dpt.distributed import init_from_env
from mergekit_dpt.dpt.joint import JointResult, joint_reasoning
from mergekit_dpt.dpt.log import read_log
from mergekit_dpt.dpt.masks import load_mask_file, pack_bits, save_mask_file, unpack_bits
from mergekit_dpt.dpt.materials import DPTResult
from mergekit_dpt.dpt.mtl import CAGrad, MeanGrad, MTLResult, PCGrad, SumGrad, cagrad, mtl_train, pcgrad
from mergekit_dpt.dpt.probe import AllocationProbe, probe_allocation
from mergekit_dpt.dpt.scope import Outside
from mergekit_dpt.dpt.sharding import FSDP
from mergekit_dpt.dpt.trainer import DPTTrainer, StepInfo

__all__ = [
    "FSDP",
    "AllocationProbe",
    "CAGrad",
    "DPTResult",
    "DPTTrainer",
    "JointResult",
    "MTLResult",
    "MeanGrad",
    "Order",
    "Outside",
    "PCGrad",
    "Schedule",
    "StepInfo",
    "SumGrad",
    "cagrad",
    "init_from_env",
    "joint_reasoning",
    "load_mask_file",
    "mtl_train",
    "pack_bits",
    "pcgrad",
    "probe_allocation",
    "read_log",
    "save_mask_file",
    "unpack_bits",
]
