"""``della``: DELLA-Merging with MagPrune (Deep et al., arXiv 2406.11617), per row as the reference.

Per tensor and per row (last dimension; 1-D = one row; 0-d tensors kept whole), rank |delta|
ascending (ties by position), give rank r of n the keep-probability
p = density - epsilon + 2 epsilon (r - 1) / (n - 1), keep each entry with its probability (a seeded
generator) and divide it by p (``rescale``). Then elect the sign of sum_t w_t delta~_t (a zero sum
counts as +), average the agreeing entries weighted by w_t, and scale by lambda.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge import steps
from mergekit_dpt.merge.context import TaskTensor, TensorContext
from mergekit_dpt.merge.methods.breadcrumbs import row_blocks
from mergekit_dpt.merge.methods.ties import TiesCore, ties_merge_chunks
from mergekit_dpt.merge.params import PerTask, param, task_value
from mergekit_dpt.merge.registry import MethodSpec


@dataclass(frozen=True)
class DellaParams:
    density: float | tuple[float, ...] = param(0.7, "mean keep probability (README run: drop rate 0.3)", low=0, high=1,
        low_open=True, per_task=True)
    epsilon: float | tuple[float, ...] = param(
        0.07, "half-width of the keep-probability window (README: window 0.14)", low=0,
        high=1, high_open=True, per_task=True)
    rescale: bool = param(True, "divide each kept entry by its keep probability")
    lam: float = param(1.1, "scaling coefficient lambda (README run: 1.1)", name="lambda")

    def __post_init__(self) -> None:
        densities, epsilons = _tuple(self.density), _tuple(self.epsilon)
        for i in range(max(len(densities), len(epsilons))):
            density, epsilon = densities[i % len(densities)], epsilons[i % len(epsilons)]
            if not (density - epsilon > 0 and density + epsilon <= 1):
                raise ParameterError(f"method 'della': density - epsilon and density + epsilon must lie in (0, 1], "
                                     f"got density={density}, epsilon={epsilon}")


def _tuple(value: PerTask) -> tuple[float, ...]:
    return value if isinstance(value, tuple) else (float(value),)


def della_prepare(delta: torch.Tensor, task: TaskTensor, p: DellaParams) -> torch.Tensor:
    if len(task.shape) == 0 or delta.numel() == 0:
        return delta
    density, epsilon = task_value(p.density, task.task), task_value(p.epsilon, task.task)
    generator = task.generator("della")
    for block in row_blocks(delta.view(-1, task.shape[-1])):
        probs = steps.della_probabilities(block, density, epsilon)
        keep = torch.rand(block.shape, generator=generator, dtype=probs.dtype) < probs
        kept = block / probs if p.rescale else block
        block.copy_(steps.trim(kept, keep))
    return delta


def della_combine(ctx: TensorContext, p: DellaParams) -> torch.Tensor:
    return ties_merge_chunks(ctx, TiesCore(None, "positive", "mean"), p.lam, ctx.out)


DELLA = MethodSpec(
    name="della",
    summary="DELLA: magnitude-ranked random drop per row (MagPrune), sign election, weighted mean.",
    reference="Deep et al., 'DELLA-Merging', arXiv 2406.11617; declare-lab/della.",
    params=DellaParams,
    combine=della_combine,
    prepare=della_prepare,
    uses_seed=True,
)

SPECS = (DELLA,)
