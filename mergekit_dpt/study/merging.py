"""Merges of the study's materials, in memory, and their evaluation.

``Materials`` names a base and the two task models: the plain fine-tunes (base = the pretrained model)
or the DPT materials (base = the DPT folder's ``base.safetensors``, the same Theta_0; ``sparse`` then
restricts each task to its DPT mask by itself). Every merge runs through :func:`mergekit_dpt.merge.merge`
over the whole model (encoder and both decoders), the paper's global top-K.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mergekit_dpt.merge import merge
from mergekit_dpt.study.config import StudyConfig

State = dict[str, torch.Tensor]


@dataclass(frozen=True)
class Materials:
    base: Path
    plan: Path
    pred: Path
    dpt: bool

    @classmethod
    def from_dpt(cls, folder: Path) -> Materials:
        return cls(folder / "base.safetensors", folder / "plan.safetensors", folder / "pred.safetensors", True)

    def task(self, name: str) -> Path:
        return self.plan if name == "plan" else self.pred


def merge_settings(cfg: StudyConfig) -> dict[str, tuple[str, dict[str, Any]]]:
    """Display name -> (registered method, parameters) of the study's merges."""
    return {
        "Task Arithmetic": ("task_arithmetic", {"lam": cfg.ta_lambda}),
        "TIES": ("ties", {"k": cfg.ties_k}),
        "Sparse Merging": ("sparse", {"k": cfg.sm_k}),
        "Localize-and-Stitch": ("localize_stitch", {"k": cfg.ls_k}),
        "T-Switch": ("tswitch", {"drop_ratio": cfg.tswitch_drop}),
    }


DPT_NAMES = {"Task Arithmetic": "DPT + TA", "TIES": "DPT + TIES", "Sparse Merging": "DPT + SM"}


def merged(method: str, materials: Materials, tasks: tuple[str, ...] = ("plan", "pred"), **params: Any) -> State:
    """The merged state dict of ``tasks`` (in this order: per-task parameters such as k follow it)."""
    inputs = [str(materials.task(t)) for t in tasks]
    return merge(method, str(materials.base), inputs, **params).to_dict()


def changed_coordinates(base: Mapping[str, torch.Tensor], state: Mapping[str, torch.Tensor]) -> State:
    """``name -> bool mask`` of the coordinates a merge changed (what Joint Reasoning must keep)."""
    return {k: state[k] != base[k] for k in state if state[k].is_floating_point()}


ENCODER_PREFIXES = ("embed.", "local_former.", "global_former.")  # the shared encoder (motion.dpt_stage)


def encoder_cosine(materials: Materials) -> float:
    """Cosine similarity of the two task vectors over the shared encoder's floating parameters."""
    from mergekit_dpt.motion.checkpoint import load_model

    base, plan, pred = (load_model(p).state_dict() for p in (materials.base, materials.plan, materials.pred))
    names = [k for k in base if k.startswith(ENCODER_PREFIXES) and base[k].is_floating_point()]
    dot = a2 = b2 = 0.0
    for k in names:
        a, b = (plan[k] - base[k]).double(), (pred[k] - base[k]).double()
        dot, a2, b2 = dot + float((a * b).sum()), a2 + float((a * a).sum()), b2 + float((b * b).sum())
    return dot / (a2**0.5 * b2**0.5) if a2 > 0 and b2 > 0 else 0.0


class Evaluator:
    """Loads state dicts into one template model of the base's architecture and scores them."""

    def __init__(self, base: Path, score: Callable[[nn.Module], Any], device: str = "cpu") -> None:
        from mergekit_dpt.motion.checkpoint import load_model

        self.template = load_model(base, device)
        self.base_state = {k: v.detach().clone() for k, v in self.template.state_dict().items()}
        self.score = score

    def model(self, state: Mapping[str, torch.Tensor]) -> nn.Module:
        """A fresh module holding ``state`` (for training it further)."""
        module = copy.deepcopy(self.template)
        module.load_state_dict(dict(state))
        return module

    def __call__(self, state: Mapping[str, torch.Tensor]) -> Any:
        self.template.load_state_dict(dict(state))
        return self.score(self.template)
