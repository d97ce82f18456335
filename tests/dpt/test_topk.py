"""The hinted allocator returns exactly what select_topk(exact_count) returns, on both paths."""

from __future__ import annotations

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mergekit_dpt.dpt.masks import MaskSet
from mergekit_dpt.dpt.topk import TopKAllocator
from mergekit_dpt.select import select_topk

SHAPES = {"a": torch.Size([3, 4]), "b": torch.Size([7]), "c": torch.Size([2, 2, 2])}


def _expected(grads: dict[str, torch.Tensor | None], count: int, eligible: dict[str, torch.Tensor]) -> dict[str, list]:
    filled = {n: g if g is not None else torch.zeros(SHAPES[n]) for n, g in grads.items()}
    sel = select_topk(filled, count=count, eligible=eligible)
    return {n: torch.nonzero(sel.mask(n, filled[n], eligible[n]).reshape(-1)).reshape(-1).tolist() for n in filled}


def _got(alloc_index: dict[str, torch.Tensor]) -> dict[str, list]:
    return {n: alloc_index[n].tolist() if n in alloc_index else [] for n in SHAPES}


values = st.sampled_from([0.0, -0.0, 0.25, -0.25, 0.5, 1.0, -1.0, 2.0, 3.0, 1e-3, -7.5])


@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_hinted_and_radix_paths_equal_select_topk(data: st.DataObject) -> None:
    grads: dict[str, torch.Tensor | None] = {}
    for name, shape in SHAPES.items():
        if data.draw(st.booleans(), label=f"{name} missing") and name == "b":
            grads[name] = None
        else:
            flat = data.draw(st.lists(values, min_size=shape.numel(), max_size=shape.numel()), label=name)
            grads[name] = torch.tensor(flat).view(shape)
    masks = MaskSet(["t", "u"], SHAPES, torch.device("cpu"))
    taken = {n: torch.tensor(data.draw(st.lists(st.booleans(), min_size=s.numel(), max_size=s.numel())))
             for n, s in SHAPES.items()}
    masks.add("u", {n: torch.nonzero(t).reshape(-1) for n, t in taken.items()}, fresh=True)
    pool = masks.unassigned()
    eligible = {n: pool.full(n) for n in SHAPES}
    available = sum(int(e.sum()) for e in eligible.values())
    count = data.draw(st.integers(0, available))
    limits: dict[str, int] = {}
    if data.draw(st.booleans(), label="prune"):  # tiny limits: the gather prunes as it goes
        limits = {"gather_factor": 1, "gather_min": data.draw(st.integers(0, 6))}
    hint = data.draw(st.sampled_from([0.0, 1e-4, 0.2, 0.3, 1.0, 2.5, 100.0]))
    answers = []
    for few_syncs in (False, True):  # the CPU path and the device path (one host sync), forced on the CPU
        allocator = TopKAllocator(list(SHAPES), SHAPES, dict.fromkeys(SHAPES, torch.float32), **limits,
                                  few_syncs=few_syncs)
        allocator.hints["s"] = hint
        alloc = allocator.select(grads, count, pool, "s")
        assert _got(dict(alloc.index)) == _expected(grads, count, eligible), few_syncs
        assert alloc.count == count
        answers.append((alloc.threshold, alloc.gathered, allocator.hints["s"]))
    assert answers[0] == answers[1]  # the same threshold, path and next hint (a saved state's hints)


def test_gathered_path_is_used_when_the_hint_is_good() -> None:
    gen = torch.Generator().manual_seed(0)
    shapes = {"w": torch.Size([200, 50]), "v": torch.Size([3000])}
    grads: dict[str, torch.Tensor | None] = {n: torch.randn(s, generator=gen) for n, s in shapes.items()}
    masks = MaskSet(["t"], shapes, torch.device("cpu"))
    allocator = TopKAllocator(list(shapes), shapes, dict.fromkeys(shapes, torch.float32))
    first = allocator.select(grads, 40, masks.unassigned(), "t")
    assert not first.gathered  # no hint yet: radix selection
    masks.add("t", first.index, fresh=True)
    second = allocator.select(grads, 40, masks.unassigned(), "t")
    assert second.gathered
    eligible = {n: masks.unassigned().full(n) for n in shapes}
    sel = select_topk(grads, count=40, eligible=eligible)
    for name in shapes:
        expected = torch.nonzero(sel.mask(name, grads[name], eligible[name]).reshape(-1)).reshape(-1)
        assert torch.equal(second.index.get(name, torch.empty(0, dtype=torch.long)), expected)


def test_pruned_gather_stays_exact_and_keeps_the_gather_path() -> None:
    gen = torch.Generator().manual_seed(1)
    shapes = {f"t{i}": torch.Size([500]) for i in range(6)}
    grads: dict[str, torch.Tensor | None] = {n: torch.randn(s, generator=gen) for n, s in shapes.items()}
    masks = MaskSet(["t"], shapes, torch.device("cpu"))
    allocator = TopKAllocator(list(shapes), shapes, dict.fromkeys(shapes, torch.float32), gather_factor=2, gather_min=0)
    allocator.hints["t"] = 1e-6  # far too low: almost everything qualifies until pruning raises it
    alloc = allocator.select(grads, 25, masks.unassigned(), "t")
    assert alloc.gathered  # answered from the pruned gather, no radix selection
    eligible = {n: masks.unassigned().full(n) for n in shapes}
    sel = select_topk(grads, count=25, eligible=eligible)
    for name in shapes:
        expected = torch.nonzero(sel.mask(name, grads[name], eligible[name]).reshape(-1)).reshape(-1)
        assert torch.equal(alloc.index.get(name, torch.empty(0, dtype=torch.long)), expected)


def test_forced_overlap_pool_takes_only_other_tasks_coordinates() -> None:
    shapes = {"w": torch.Size([10])}
    masks = MaskSet(["t", "u"], shapes, torch.device("cpu"))
    masks.add("u", {"w": torch.tensor([1, 3, 5, 7])}, fresh=True)
    masks.add("t", {"w": torch.tensor([0, 3])}, fresh=False)  # 3 shared already, 0 counted as fresh below
    grads: dict[str, torch.Tensor | None] = {"w": torch.arange(10, dtype=torch.float32)}
    pool = masks.owned_by_others("t")
    assert pool.full("w").nonzero().reshape(-1).tolist() == [1, 5, 7]
    alloc = TopKAllocator(["w"], shapes, {"w": torch.float32}).select(grads, 2, pool, "o")
    assert alloc.index["w"].tolist() == [5, 7]
