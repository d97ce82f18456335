"""``model_stock``: Model Stock (Jang et al., ECCV 2024, arXiv 2403.19522) as mergekit computes it.

Per tensor (``filter_wise``: per row, the last dimension; a 1-D tensor is one row), cos is the mean
over pairs of fine-tuned models of cos(tau_i, tau_j) (norm product floored at 1e-6, clamped to
[-1, 1]); with N models, t = N cos / (1 + (N - 1) cos) (0 when the denominator is below 1e-6),
and the result is theta_0 + t * mean_i tau_i (= t * mean of the models + (1 - t) theta_0).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge.context import TensorStats
from mergekit_dpt.merge.params import param
from mergekit_dpt.merge.spec import MethodSpec


@dataclass(frozen=True)
class ModelStockParams:
    filter_wise: bool = param(False, "one interpolation factor per row instead of per tensor (mergekit filter_wise)")


def _rows(delta: torch.Tensor, filter_wise: bool) -> torch.Tensor:
    """The vectors whose angles count: rows of the last dimension (filter_wise), or the whole tensor."""
    if not filter_wise:
        return delta.reshape(-1)
    return delta.reshape(1, -1) if delta.dim() <= 1 else delta


def stock_ratio(rows: Sequence[torch.Tensor]) -> torch.Tensor:
    """t per vector, shaped ``rows[0].shape[:-1] + (1,)``, from the mean pairwise cosine."""
    cosines = []
    for i, a in enumerate(rows):
        for b in rows[i + 1:]:
            product = torch.linalg.vector_norm(a, dim=-1) * torch.linalg.vector_norm(b, dim=-1)
            cosines.append(((a * b).sum(dim=-1) / product.clamp(min=1e-6)).clamp(-1, 1))
    cos = torch.stack(cosines).mean(dim=0).unsqueeze(-1)
    n = len(rows)
    denominator = 1 + (n - 1) * cos
    singular = denominator.abs() < 1e-6  # mergekit 0.1.5: t = 0 (the base) when it vanishes
    return torch.where(singular, torch.zeros_like(cos), n * cos / torch.where(singular, 1, denominator))


def model_stock_combine(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
                        p: ModelStockParams, stats: TensorStats) -> torch.Tensor:
    if len(deltas) < 2:
        raise ParameterError(f"model_stock needs at least two fine-tuned models besides the base "
                             f"(tensor {stats.name!r} got {len(deltas)})")
    rows = [_rows(d, p.filter_wise) for d in deltas]
    mean = torch.stack(rows).mean(dim=0)
    return (stock_ratio(rows) * mean).reshape(deltas[0].shape)


def _validate(p: ModelStockParams, weights: tuple[float, ...]) -> None:
    if len(weights) < 2:
        raise ParameterError(f"model_stock needs at least two fine-tuned models besides the base, got {len(weights)}")


MODEL_STOCK = MethodSpec(
    name="model_stock",
    summary="Model Stock: theta_0 + t * mean task vector, t from the mean pairwise cosine of the task vectors.",
    reference="Jang et al., 'Model Stock', ECCV 2024 (arXiv 2403.19522); mergekit 'model_stock'.",
    params=ModelStockParams,
    combine=model_stock_combine,
    check=_validate,
)

SPECS = (MODEL_STOCK,)
