"""From the tensor names of a PEFT LoRA file to a plan per base tensor, checked against the base.

PEFT saves ``base_model.model.<module>.lora_A.weight`` (an adapter name such as ``.default`` may sit
before ``.weight`` in other tools' files), ``<module>.lora_B.bias`` (``lora_bias``),
``<module>.lora_embedding_A`` / ``_B`` (embedding LoRA), ``<module>.lora_magnitude_vector`` (DoRA),
and full tensors (``modules_to_save``, ``bias="all"/"lora_only"``, an embedding's ``base_layer``)
under their module's name. Each maps onto one tensor of the base; a name that does not, a shape that
disagrees or a tensor of another adapter type is a CheckpointError naming the adapter, the tensor
and the base.
"""

from __future__ import annotations

import difflib
import re
from dataclasses import dataclass, field
from typing import Any

from mergekit_dpt.adapters.config import AdapterConfig
from mergekit_dpt.errors import CheckpointError, ShapeMismatchError

PREFIX = "base_model.model."
LORA_NAME = re.compile(r"^(?P<module>.+)\.lora_(?P<ab>A|B)(?:\.(?P<adapter>[^.]+))?\.(?P<param>weight|bias)$")
EMBEDDING_NAME = re.compile(r"^(?P<module>.+)\.lora_embedding_(?P<ab>A|B)(?:\.(?P<adapter>[^.]+))?$")
MAGNITUDE_NAME = re.compile(r"^(?P<module>.+)\.lora_magnitude_vector(?:\.(?P<adapter>[^.]+))?(?:\.weight)?$")
SAVED_NAME = re.compile(r"^(?P<module>.+)\.(?:modules_to_save\.(?P<adapter>[^.]+)|base_layer)\.(?P<param>[^.]+)$")
# tensor names of adapter types that are not a plain low-rank sum
FOREIGN_NAME = re.compile(r"(^|\.)(hada_|lokr_|vera_|ia3_|oft_|boft_|lora_)[^.]*")


@dataclass
class Plan:
    """How the delta of one base tensor is formed from the adapter's tensors."""

    key: str  # the base tensor
    module: str
    a: str | None = None  # low-rank factors: delta += scale * (B @ A), transposed when `transpose`
    b: str | None = None
    scale: float = 1.0
    transpose: bool = False
    embedding: bool = False
    replace: str | None = None  # a full tensor that replaces the base's (delta += saved - base)
    bias: str | None = None  # lora_B.bias: delta += scale * bias
    magnitude: str | None = None  # DoRA: the row magnitudes
    sources: list[str] = field(default_factory=list)


class Planner:
    """Builds the plans of one adapter file against a base (headers only)."""

    def __init__(self, label: str, config: AdapterConfig, adapter: Any, base: Any) -> None:
        self.label, self.config, self.adapter, self.base = label, config, adapter, base
        self.base_label = str(base.path)
        self.plans: dict[str, Plan] = {}
        self.adapters: set[str] = set()

    def build(self) -> dict[str, Plan]:
        for name in self.adapter.keys():
            self._add(name)
        if len(self.adapters) > 1:
            raise CheckpointError(f"{self.label} holds the weights of several adapters ({sorted(self.adapters)}); "
                                  "save each adapter on its own (PeftModel.save_pretrained(selected_adapters=...))")
        for plan in self.plans.values():
            self._check(plan)
        return dict(sorted(self.plans.items()))

    def _plan(self, key: str, module: str, name: str) -> Plan:
        if key not in self.base:
            raise CheckpointError(
                f"{self.label}: tensor {name!r} adapts {key!r}, which base {self.base_label} does not hold"
                f"{_nearest(key, self.base.keys())}; pass the base model this adapter was trained on"
            )
        if not self.base.dtype(key).is_floating_point:
            raise CheckpointError(
                f"{self.label}: tensor {name!r} adapts {key!r}, which base {self.base_label} stores as "
                f"{self.base.dtype(key)} (a quantized base?); pass the unquantized base model"
            )
        plan = self.plans.setdefault(key, Plan(key, module))
        plan.sources.append(name)
        return plan

    def _add(self, name: str) -> None:
        inner = name[len(PREFIX):] if name.startswith(PREFIX) else name
        handlers = ((LORA_NAME, self._lora), (EMBEDDING_NAME, self._embedding), (MAGNITUDE_NAME, self._magnitude))
        for pattern, handler in handlers:
            match = pattern.match(inner)
            if match:
                if match.group("adapter"):
                    self.adapters.add(match.group("adapter"))
                handler(name, match)
                return
        if FOREIGN_NAME.search(inner):
            raise CheckpointError(f"{self.label}: tensor {name!r} belongs to an adapter type that is not plain LoRA; "
                                  "merge it into its base with peft (merge_and_unload) and pass the full model")
        saved = SAVED_NAME.match(inner)
        if saved:
            if saved.group("adapter"):
                self.adapters.add(saved.group("adapter"))
            module, key = saved.group("module"), f"{saved.group('module')}.{saved.group('param')}"
        else:
            module, key = inner.rpartition(".")[0], inner
        plan = self._plan(key, module, name)
        if plan.replace is not None:
            raise CheckpointError(f"{self.label}: tensors {plan.replace!r} and {name!r} both replace {key!r}")
        plan.replace = name

    def _lora(self, name: str, match: re.Match[str]) -> None:
        module, ab, param = match.group("module"), match.group("ab"), match.group("param")
        if param == "bias":
            if ab != "B":
                raise CheckpointError(f"{self.label}: tensor {name!r} is a bias of lora_A, which LoRA never has")
            self._plan(f"{module}.bias", module, name).bias = name
            return
        plan = self._plan(f"{module}.weight", module, name)
        _set_factor(plan, ab, name, self.label)
        plan.transpose = self.config.fan_in_fan_out

    def _embedding(self, name: str, match: re.Match[str]) -> None:
        module = match.group("module")
        plan = self._plan(f"{module}.weight", module, name)
        _set_factor(plan, match.group("ab"), name, self.label)
        plan.embedding = plan.transpose = True

    def _magnitude(self, name: str, match: re.Match[str]) -> None:
        module = match.group("module")
        self._plan(f"{module}.weight", module, name).magnitude = name

    def _check(self, plan: Plan) -> None:
        if (plan.a is None) != (plan.b is None):
            present = plan.a or plan.b
            raise CheckpointError(f"{self.label}: tensor {present!r} has no partner (lora_A and lora_B come in "
                                  "pairs); the adapter file is incomplete")
        target = self.base.shape(plan.key)
        if plan.a is not None and plan.b is not None:
            self._check_factors(plan, target)
        if plan.replace is not None:
            self._check_shape(plan.replace, self.adapter.shape(plan.replace), target, plan.key)
        if plan.bias is not None:
            self._check_shape(plan.bias, self.adapter.shape(plan.bias), target, plan.key)
            bias_plan = self.plans.get(f"{plan.module}.weight")
            rank = self.adapter.shape(bias_plan.a)[0] if bias_plan is not None and bias_plan.a else self.config.r
            plan.scale = self.config.scaling(plan.module, rank)
        self._check_dora(plan, target)

    def _check_factors(self, plan: Plan, target: tuple[int, ...]) -> None:
        # A: (r, in) or (r, num_embeddings) or a conv kernel (r, in, k...); B: (out, r) or (out, r, 1...)
        a_shape, b_shape = self.adapter.shape(str(plan.a)), self.adapter.shape(str(plan.b))
        if len(a_shape) < 2 or len(b_shape) < 2 or a_shape[0] != b_shape[1] or any(d != 1 for d in b_shape[2:]):
            raise CheckpointError(
                f"{self.label}: tensors {plan.a!r} {list(a_shape)} and {plan.b!r} {list(b_shape)} are no LoRA pair "
                "(B @ A needs A: (r, in) and B: (out, r)); the adapter file is corrupt or of another variant"
            )
        rank = a_shape[0]
        expected = self.config.rank_alpha(plan.module)[0]
        if rank != expected:
            raise CheckpointError(f"{self.label}: tensor {plan.a!r} has rank {rank} but adapter_config.json gives "
                                  f"{plan.module!r} rank {expected}; the config does not belong to these weights")
        shape = (b_shape[0], *a_shape[1:])
        if plan.transpose:
            shape = (a_shape[1], b_shape[0]) if len(a_shape) == 2 else shape
        self._check_shape(str(plan.a), shape, target, plan.key, what="its delta has shape")
        plan.scale = self.config.scaling(plan.module, rank)

    def _check_dora(self, plan: Plan, target: tuple[int, ...]) -> None:
        if plan.magnitude is None:
            if self.config.use_dora and plan.a is not None and not plan.embedding:
                raise CheckpointError(f"{self.label}: use_dora is set but {plan.module!r} has no "
                                      "lora_magnitude_vector; the adapter file is incomplete")
            return
        if plan.a is None or plan.embedding or len(target) != 2:
            raise CheckpointError(f"{self.label}: tensor {plan.magnitude!r} is a DoRA magnitude of {plan.key!r}, "
                                  "which is no LoRA-adapted linear layer; only DoRA on linear layers is supported")
        rows = target[1] if plan.transpose else target[0]
        self._check_shape(plan.magnitude, self.adapter.shape(plan.magnitude), (rows,), plan.key)

    def _check_shape(self, name: str, shape: tuple[int, ...], target: tuple[int, ...], key: str,
                     what: str = "has shape") -> None:
        if tuple(shape) != tuple(target):
            raise ShapeMismatchError(
                f"{self.label}: tensor {name!r} {what} {list(shape)}, but {key!r} has shape {list(target)} in base "
                f"{self.base_label}; pass the base model this adapter was trained on"
            )


def _set_factor(plan: Plan, ab: str, name: str, label: str) -> None:
    current = plan.a if ab == "A" else plan.b
    if current is not None:
        raise CheckpointError(f"{label}: tensors {current!r} and {name!r} are both lora_{ab} of {plan.module!r}")
    if ab == "A":
        plan.a = name
    else:
        plan.b = name


def _nearest(key: str, keys: list[str]) -> str:
    close = difflib.get_close_matches(key, keys, n=1, cutoff=0.6)
    return f" (closest: {close[0]!r})" if close else ""
