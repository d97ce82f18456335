"""The fast paths of the per-tensor methods give the bytes of the implementations they replaced.

Each ``_old_*`` below is a copy of the code as it was before (stable argsorts, ``torch.where``,
``torch.rand``, the radix selector); the new code must match it bit for bit on tensors full of ties,
zeros of both signs, and (where the old code accepted them) infinities and NaNs.
"""

from __future__ import annotations

import math
from fractions import Fraction

import pytest
import torch

from mergekit_dpt.merge import steps
from mergekit_dpt.merge.context import TaskTensor
from mergekit_dpt.merge.methods import breadcrumbs, dare, della, tswitch
from mergekit_dpt.select import MappingSource, TieRule, scope_sizes, select_scoped


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal bytes (so -0.0 != 0.0 and NaN == NaN of the same payload)."""
    return a.shape == b.shape and a.dtype == b.dtype and torch.equal(
        a.contiguous().view(torch.uint8), b.contiguous().view(torch.uint8))


def _tensor(kind: str, shape: tuple[int, ...], seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(shape, generator=g)
    if kind == "ties":  # few distinct magnitudes: ties everywhere, both zeros
        x = torch.randint(-3, 4, shape, generator=g).float() * 0.25
        x[torch.rand(shape, generator=g) < 0.1] = -0.0
    elif kind == "inf":
        x.view(-1)[:: max(1, x.numel() // 7)] = math.inf
        x.view(-1)[1 :: max(1, x.numel() // 5)] = -math.inf
    return x


SHAPES = [(3, 1000), (200, 64), (1, 5000), (70, 3000)]


def _old_della_probabilities(values: torch.Tensor, density: float, epsilon: float) -> torch.Tensor:
    n = values.shape[-1]
    order = torch.argsort(values.abs(), dim=-1, stable=True)
    rank = torch.empty_like(order)
    rank.scatter_(-1, order, torch.arange(n, device=values.device).expand_as(order))
    if n == 1:
        return torch.full(values.shape, density, dtype=values.dtype, device=values.device)
    rho = rank.to(values.dtype) / (n - 1)
    return (density - epsilon) + 2 * epsilon * rho


def _old_della_prepare(delta: torch.Tensor, task: TaskTensor, p: della.DellaParams) -> torch.Tensor:
    density, epsilon = della.task_value(p.density, task.task), della.task_value(p.epsilon, task.task)
    rows = delta.view(-1, task.shape[-1])
    draws = torch.rand(rows.shape, generator=task.generator("della"), dtype=delta.dtype)
    l1 = p.rescale and p.rescale_to == "l1"
    before = float(delta.abs().sum()) if l1 else 0.0
    for block, uniform in zip(steps.row_blocks(rows), steps.row_blocks(draws)):
        probs = _old_della_probabilities(block, density, epsilon)
        kept = block / probs if p.rescale and not l1 else block
        block.copy_(torch.where(uniform < probs, kept, torch.zeros((), dtype=kept.dtype)))
    after = float(delta.abs().sum()) if l1 else 0.0
    if l1 and before >= 1e-7 and after >= 1e-7:
        delta.mul_(before / after)
    return delta


def _old_sorted_rank_window(values: torch.Tensor, drop_top: int, keep: int) -> torch.Tensor:
    magnitude = values.abs()
    order = torch.argsort(magnitude, dim=-1, descending=True, stable=True)
    rank = torch.empty_like(order)
    positions = torch.arange(magnitude.shape[-1]).expand_as(order)
    rank.scatter_(-1, order, positions)
    return (rank >= drop_top) & (rank < drop_top + keep)


def _old_dare_drop(delta: torch.Tensor, task: TaskTensor, drop_rate: float, rescale: str) -> torch.Tensor:
    before = float(delta.abs().sum(dtype=torch.float64)) if rescale == "l1" else 0.0
    keep = torch.rand(delta.numel(), generator=task.generator("dare")) >= drop_rate
    kept = torch.where(keep.view(delta.shape), delta, torch.zeros((), dtype=delta.dtype), out=delta)
    if rescale == "inverse" and drop_rate < 1:
        kept.div_(1.0 - drop_rate)
    if rescale == "l1":
        after = float(delta.abs().sum(dtype=torch.float64))
        delta.mul_(steps.l1_rescale_factor(before, after))
    return delta


def _old_tswitch_prepare(delta: torch.Tensor, drop_ratio: float, block: int) -> torch.Tensor:
    blocks = [slice(i, min(i + block, delta.numel())) for i in range(0, delta.numel(), block)]
    tensors, eligible, scope_of = {}, {}, {}
    for c, sl in enumerate(blocks):
        for group, mask in ((0, delta[sl] > 0), (1, delta[sl] < 0)):
            tensors[f"{group}/{c}"], eligible[f"{group}/{c}"], scope_of[f"{group}/{c}"] = delta[sl], mask, group
    source = MappingSource(tensors)
    sizes = scope_sizes(source, scope_of, eligible)
    requests = []
    for group in (0, 1):
        size = sizes.get(group, 0)
        count = math.floor(size * (1 - Fraction(str(drop_ratio))))
        requests.append((group, count if count > 0 else size))
    pos, neg = select_scoped(source, requests, TieRule.EXACT_GE, scope_of, eligible)
    squares, nnz = 0.0, 0
    for c, sl in enumerate(blocks):
        keep = pos.mask(f"0/{c}", delta[sl], eligible[f"0/{c}"]) | neg.mask(f"1/{c}", delta[sl], eligible[f"1/{c}"])
        kept = torch.where(keep, delta[sl], torch.zeros((), dtype=delta.dtype))
        squares += float(kept.double().square().sum())
        nnz += int(torch.count_nonzero(kept))
        delta[sl] = torch.sign(kept)
    return delta.mul_(math.sqrt(squares / nnz) if nnz else 0.0)


@pytest.mark.parametrize("pieces", [[100], [65_536, 1, 70_000], [3, 5, 200_001]])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_uniform_draws_in_pieces_are_one_torch_rand(pieces: list[int], dtype: torch.dtype) -> None:
    seed = 0x7FFF_FFFF_FFFF_FFFF
    expected = torch.rand(sum(pieces), generator=torch.Generator().manual_seed(seed), dtype=dtype)
    draws = steps.UniformDraws(torch.Generator().manual_seed(seed), dtype)
    buffer = torch.empty(max(pieces), dtype=dtype)
    got = [draws.take(n).clone() if i % 2 else draws.take(n, buffer).clone() for i, n in enumerate(pieces)]
    assert _same(torch.cat(got), expected)


def test_random_drop_is_the_mask_of_torch_rand() -> None:
    x = _tensor("inf", (300, 700), 2)
    expected = torch.where(torch.rand(x.numel(), generator=torch.Generator().manual_seed(4)).view(x.shape) >= 0.3,
                           x, torch.zeros(()))
    assert _same(steps.random_drop_(x.clone(), 0.3, torch.Generator().manual_seed(4)), expected)


def test_abs_sum64_is_the_float64_sum() -> None:
    x = _tensor("normal", (400, 999), 3)
    assert steps.abs_sum64(x) == float(x.abs().sum(dtype=torch.float64))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
def test_keep_only_is_where(dtype: torch.dtype) -> None:
    x = _tensor("inf", (50, 77), 4).to(dtype)
    x.view(-1)[::11] = -0.0
    x.view(-1)[3::13] = math.nan
    keep = torch.rand(x.shape, generator=torch.Generator().manual_seed(5)) < 0.5
    expected = torch.where(keep, x, torch.zeros((), dtype=dtype))
    assert _same(steps.keep_only_(x.clone(), keep), expected)
    assert _same(steps.trim(x, keep), expected)


@pytest.mark.parametrize("kind", ["normal", "ties", "inf"])
@pytest.mark.parametrize("shape", SHAPES)
def test_della_probabilities_equal_the_argsort(kind: str, shape: tuple[int, int]) -> None:
    x = _tensor(kind, shape, 6)
    assert _same(steps.della_probabilities(x, 0.6, 0.2), _old_della_probabilities(x, 0.6, 0.2))
    x.view(-1)[7] = math.nan  # the NaN route
    assert _same(steps.della_probabilities(x, 0.6, 0.2), _old_della_probabilities(x, 0.6, 0.2))


@pytest.mark.parametrize("kind", ["normal", "ties", "inf"])
@pytest.mark.parametrize("shape", SHAPES)
def test_rank_window_equals_the_old_sort(kind: str, shape: tuple[int, int]) -> None:
    x = _tensor(kind, shape, 7)
    n = shape[-1]
    for drop, keep in [(0, 1), (n // 100, n * 15 // 100), (3, n), (n - 1, 5), (n, 1), (2, 0), (0, n)]:
        assert torch.equal(steps.rank_window(x, drop, keep), _old_sorted_rank_window(x, drop, keep)), (drop, keep)


@pytest.mark.parametrize("params", [{}, {"rescale_to": "l1", "consensus": False}, {"rescale": False},
                                    {"density": 0.5, "epsilon": 0.3}])
@pytest.mark.parametrize(("kind", "seed"), [("normal", 1), ("ties", 2)])
def test_della_prepare_matches_the_old_code(params: dict[str, object], kind: str, seed: int) -> None:
    p = della.DellaParams(**params)  # type: ignore[arg-type]
    for shape in [(300, 700), (5000,), (2, 3)]:
        x = _tensor(kind, shape, seed).reshape(-1)
        task = TaskTensor("layer.w", 1, shape, seed)
        assert _same(della.della_prepare(x.clone(), task, p), _old_della_prepare(x.clone(), task, p)), shape


@pytest.mark.parametrize("rescale", ["inverse", "l1", "none"])
@pytest.mark.parametrize("drop_rate", [0.0, 0.5, 0.9, 1.0])
def test_dare_drop_matches_the_old_code(rescale: str, drop_rate: float) -> None:
    for seed, shape in [(1, (400, 300)), (2, (70_000,)), (3, (5,))]:
        x = _tensor("normal", shape, seed)
        task = TaskTensor("layer.w", 0, shape, seed)
        assert _same(dare.dare_drop(x.clone(), task, drop_rate, rescale), _old_dare_drop(x.clone(), task, drop_rate,
                                                                                          rescale)), (seed, shape)


@pytest.mark.parametrize("kind", ["normal", "ties", "inf", "nan", "positive"])
@pytest.mark.parametrize("drop_ratio", [0.0, 0.6, 0.9999])
def test_tswitch_prepare_matches_the_radix_selection(kind: str, drop_ratio: float) -> None:
    x = _tensor("normal" if kind in ("nan", "positive") else kind, (600, 500), 8).reshape(-1)
    if kind == "nan":
        x[5] = math.nan
    if kind == "positive":
        x = x.abs()  # no negatives: an empty group
    task = TaskTensor("layer.w", 0, (600, 500), 0)
    got = tswitch.tswitch_prepare(x.clone(), task, tswitch.TSwitchParams(drop_ratio=drop_ratio))
    assert _same(got, _old_tswitch_prepare(x.clone(), drop_ratio, tswitch.BLOCK))


@pytest.mark.parametrize("params", [{}, {"scope": "tensor", "outliers": "mergekit", "rescale": "l1", "k": 50.0,
                                         "gamma": 1.0}])
def test_breadcrumbs_prepare_matches_the_old_sort(params: dict[str, object]) -> None:
    p = breadcrumbs.BreadcrumbsParams(**params)  # type: ignore[arg-type]
    x = _tensor("ties", (90, 800), 9).reshape(-1)
    n = 800 if p.scope == "row" else x.numel()
    drop, keep = ((breadcrumbs.floor_percent(n, 0.6), breadcrumbs.floor_percent(n, 15.0)) if not params else
                  breadcrumbs._mergekit_counts(n, 50.0, 1.0))  # type: ignore[misc]
    rows = x.view(-1, n)
    expected = torch.where(_old_sorted_rank_window(rows, drop, keep), rows, torch.zeros(())).reshape(-1)
    if p.rescale == "l1":
        expected = breadcrumbs._l1_rescale(expected, x)
    got = breadcrumbs.breadcrumbs_prepare(x.clone(), TaskTensor("w", 0, (90, 800), 0), p)
    assert _same(got, expected)
