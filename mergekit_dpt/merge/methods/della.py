"""``della``: DELLA-Merging with MagPrune (Deep et al., arXiv 2406.11617), per row as the reference.

Per tensor and per row (last dimension; 1-D = one row; 0-d tensors kept whole), rank |delta|
ascending (ties by position), give rank r of n the keep-probability
p = density - epsilon + 2 epsilon (r - 1) / (n - 1), keep each entry with its probability (a seeded
generator) and divide it by p (``rescale``). Then elect the sign of sum_t w_t delta~_t (a zero sum
counts as +), average the agreeing entries weighted by w_t, and scale by lambda.

mergekit's ``della`` / ``della_linear`` (reached through parameters, the YAML reader sets them):
``rescale_to=l1`` scales the kept entries of the tensor back to its L1 norm instead of dividing each
by its probability; ``consensus=false`` adds the weighted deltas without a sign election;
``normalize=false`` sums instead of averaging.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge import steps
from mergekit_dpt.merge.context import TaskTensor, TensorStats
from mergekit_dpt.merge.methods.ties import elect_and_merge
from mergekit_dpt.merge.params import PerTask, param, task_value
from mergekit_dpt.merge.spec import MethodSpec


@dataclass(frozen=True)
class DellaParams:
    density: float | tuple[float, ...] = param(0.7, "mean keep probability (README run: drop rate 0.3)", low=0, high=1,
        low_open=True, per_task=True)
    epsilon: float | tuple[float, ...] = param(
        0.07, "half-width of the keep-probability window (README: window 0.14)", low=0,
        high=1, high_open=True, per_task=True)
    rescale: bool = param(True, "divide each kept entry by its keep probability")
    lam: float = param(1.1, "scaling coefficient lambda (README run: 1.1)", name="lambda")
    rescale_to: str = param("probability", "with rescale: divide by each keep probability, or restore the "
        "tensor's L1 norm (mergekit)", choices=("probability", "l1"))
    consensus: bool = param(True, "elect the sign of the weighted sum (false: mergekit della_linear)")
    normalize: bool = param(True, "divide by the summed weights (of the agreeing tasks with consensus)")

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
    """MagPrune in place: per row, keep entry r with probability p_r (one draw per element), divide by p_r."""
    if len(task.shape) == 0 or delta.numel() == 0:
        return delta
    density, epsilon = task_value(p.density, task.task), task_value(p.epsilon, task.task)
    rows = delta.view(-1, task.shape[-1])
    draws = steps.UniformDraws(task.generator("della"), delta.dtype)  # = torch.rand(rows.shape), block by block
    l1 = p.rescale and p.rescale_to == "l1"
    before = float(delta.abs().sum()) if l1 else 0.0
    blocks = steps.row_blocks(rows)  # the sorts run ahead on --threads threads; the draws stay in order
    for block, order in zip(blocks, steps.ordered_map(steps.ascending_order, blocks)):
        uniform = draws.take(block.numel()).view(block.shape)
        probs = steps.della_probabilities(block, density, epsilon, order)
        keep = uniform < probs
        if p.rescale and not l1:
            block.div_(probs)
        steps.keep_only_(block, keep)
    after = float(delta.abs().sum()) if l1 else 0.0
    if l1 and before >= 1e-7 and after >= 1e-7:
        delta.mul_(before / after)
    return delta


def della_combine(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
                  p: DellaParams, stats: TensorStats) -> torch.Tensor:
    """Sign election (a zero sum counts as +) and the weighted mean of the agreeing pruned entries."""
    if not p.consensus:
        return steps.task_sum(deltas, weights, p.lam, p.normalize)
    return elect_and_merge(deltas, weights, 1.0, "mean" if p.normalize else "sum") * p.lam


DELLA = MethodSpec(
    name="della",
    summary="DELLA: magnitude-ranked random drop per row (MagPrune), sign election, weighted mean.",
    reference="Deep et al., 'DELLA-Merging', arXiv 2406.11617; declare-lab/della.",
    params=DellaParams,
    combine=della_combine,
    prepare=della_prepare,
    uses_seed=True,
    elementwise=True,
)

SPECS = (DELLA,)
