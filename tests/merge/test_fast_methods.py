"""The fast paths of the per-tensor methods give the bytes of the implementations they replaced.

Each ``_old_*`` below is a copy of the code as it was before (stable argsorts, ``torch.where``,
``torch.rand``, the radix selector); the new code must match it bit for bit on tensors full of ties,
zeros of both signs, and (where the old code accepted them) infinities and NaNs.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from fractions import Fraction

import pytest
import torch

from mergekit_dpt.merge import steps
from mergekit_dpt.merge.context import TaskTensor
from mergekit_dpt.merge.methods import breadcrumbs, dare, della, tswitch
from mergekit_dpt.select import MappingSource, Selection, TieRule, bracket_selection, scope_sizes, select_scoped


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


@pytest.fixture(params=[1, 2], ids=["1thread", "2threads"])
def threads(request: pytest.FixtureRequest) -> Iterator[int]:
    """Run with 1 and 2 torch threads (``steps.ordered_map`` then works ahead on 2 threads)."""
    before = torch.get_num_threads()
    torch.set_num_threads(request.param)
    yield request.param
    torch.set_num_threads(before)


@pytest.mark.parametrize("workers", [None, 1, 2, 3])
def test_ordered_map_keeps_the_order(workers: int | None, threads: int) -> None:
    items = list(range(23))
    assert list(steps.ordered_map(lambda i: i * i, items, workers)) == [i * i for i in items]
    assert list(steps.ordered_map(lambda i: i, [], workers)) == []


def test_threaded_della_and_breadcrumbs_match_the_old_code(threads: int) -> None:
    """Row blocks sorted / partitioned ahead on threads give the bytes of the sequential old code."""
    x = _tensor("ties", (3000, 300), 10).reshape(-1)  # several row blocks of ROW_BLOCK entries
    task = TaskTensor("layer.w", 1, (3000, 300), 3)
    p = della.DellaParams()
    assert _same(della.della_prepare(x.clone(), task, p), _old_della_prepare(x.clone(), task, p))
    rows = x.view(-1, 300)
    drop, keep = breadcrumbs.floor_percent(300, 0.6), breadcrumbs.floor_percent(300, 15.0)
    expected = torch.where(_old_sorted_rank_window(rows, drop, keep), rows, torch.zeros(())).reshape(-1)
    got = breadcrumbs.breadcrumbs_prepare(x.clone(), task, breadcrumbs.BreadcrumbsParams())
    assert _same(got, expected)


def _radix(rule: TieRule, x: torch.Tensor, k: int, names: list[str], slices: list[slice],
           eligible: torch.Tensor | None) -> Selection:
    source = MappingSource({name: x[sl] for name, sl in zip(names, slices)})
    masks = None if eligible is None else {name: eligible[sl] for name, sl in zip(names, slices)}
    return select_scoped(source, [(0, k)], rule, dict.fromkeys(names, 0), masks)[0]


@pytest.mark.parametrize("kind", ["normal", "ties", "inf", "nan", "zeros", "ineligible"])
def test_partition_selection_is_the_radix_selection(kind: str) -> None:
    """``bracket_selection`` (one NumPy partition) gives exactly the radix selector's Selection, or
    None (then the caller uses the radix selector): ties, both zeros, infinities, NaN, DPT masks."""
    n = 70_001
    x = _tensor("ties" if kind == "ties" else "normal", (n,), 11)
    eligible = None
    if kind == "inf":
        x[::97], x[5::89] = math.inf, -math.inf
    elif kind == "nan":
        x[::1001] = math.nan
    elif kind == "zeros":
        x[torch.rand(n, generator=torch.Generator().manual_seed(12)) < 0.7] = -0.0
    elif kind == "ineligible":
        eligible = torch.rand(n, generator=torch.Generator().manual_seed(13)) < 0.5
        x = x * eligible
    slices = [slice(s, min(s + 20_000, n)) for s in range(0, n, 20_000)]
    names = [f"0/{c}/w" for c in range(len(slices))]
    n_eligible = n if eligible is None else int(eligible.sum())
    answered = 0
    for rule in TieRule:
        for k in sorted({1, 7, n_eligible // 5, n_eligible // 2, n_eligible - 1, n_eligible}):
            fast = bracket_selection(rule, x, k, n_eligible, slices, names)
            if fast is not None:
                answered += 1
                assert fast == _radix(rule, x, k, names, slices, eligible), (rule, k)
    assert answered > 0 if kind != "nan" else answered == 0  # NaN magnitudes go to the radix selector


def test_partition_selection_in_a_scratch_buffer() -> None:
    x = _tensor("ties", (50_000,), 14)
    slices, names = [slice(0, 30_000), slice(30_000, 50_000)], ["0/0/w", "0/1/w"]
    scratch = torch.full((60_000,), 7, dtype=torch.int32)
    for k in (1, 999, 25_000):
        fast = bracket_selection(TieRule.EXACT_COUNT, x, k, x.numel(), slices, names, scratch)
        assert fast is not None and fast == _radix(TieRule.EXACT_COUNT, x, k, names, slices, None)
