"""Host syncs of the per-step selection, counted on the CPU with :class:`tests.dpt.syncs.HostSyncs`
(which sees what would wait on a GPU): on the device path one per request whatever the number of tensors,
and one per DPT step whatever the number of tasks (the step's requests go to the allocator as one batch)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

import pytest
import torch

from mergekit_dpt.dpt import DPTResult, DPTTrainer, StepInfo
from mergekit_dpt.dpt.masks import MaskSet
from mergekit_dpt.dpt.topk import Allocation, Request, TopKAllocator
from mergekit_dpt.select import select_topk
from tests.dpt.dpthelpers import TASKS3, TinyNet, bits_equal, make_batches
from tests.dpt.syncs import CountingAllocator, HostSyncs


def _setup(tensors: int) -> tuple[dict[str, torch.Tensor | None], MaskSet]:
    gen = torch.Generator().manual_seed(0)
    shapes = {f"layer{i:02d}.weight": torch.Size([64, 48 + i]) for i in range(tensors)}
    grads: dict[str, torch.Tensor | None] = {n: torch.randn(s, generator=gen).round(decimals=2)
                                             for n, s in shapes.items()}  # ties at the cut
    masks = MaskSet(("t", "u"), shapes, torch.device("cpu"))
    taken = {n: torch.nonzero(torch.rand(s, generator=gen).reshape(-1) < 0.3).reshape(-1) for n, s in shapes.items()}
    masks.add("u", taken, fresh=True)  # some coordinates are owned already: not eligible
    return grads, masks


def test_device_path_syncs_once_per_request_whatever_the_tensor_count() -> None:
    for tensors in (3, 30):
        grads, masks = _setup(tensors)
        shapes = {n: g.shape for n, g in grads.items() if g is not None}
        allocator = TopKAllocator(list(shapes), shapes, dict.fromkeys(shapes, torch.float32), few_syncs=True)
        pool = masks.unassigned()
        allocator.select(grads, 500, pool, "t")  # the first request has no hint: radix selection
        with HostSyncs() as syncs:
            alloc = allocator.select(grads, 500, pool, "t")
        assert alloc.gathered and syncs.count == 1, (tensors, syncs.calls)
        eligible = {n: pool.full(n) for n in shapes}
        want = select_topk({n: g for n, g in grads.items() if g is not None}, count=500, eligible=eligible)
        for name, g in grads.items():
            expected = torch.nonzero(want.mask(name, g, eligible[name]).reshape(-1)).reshape(-1)
            assert torch.equal(alloc.index.get(name, torch.empty(0, dtype=torch.int64)), expected), name


def test_cpu_path_syncs_per_tensor() -> None:
    """Why the device path exists: the CPU path (no syncs to save there) reads sizes tensor by tensor."""
    grads, masks = _setup(30)
    shapes = {n: g.shape for n, g in grads.items() if g is not None}
    allocator = TopKAllocator(list(shapes), shapes, dict.fromkeys(shapes, torch.float32), few_syncs=False)
    pool = masks.unassigned()
    allocator.select(grads, 500, pool, "t")
    with HostSyncs() as syncs:
        assert allocator.select(grads, 500, pool, "t").gathered
    assert syncs.count > 30


def _in_turn(allocator: TopKAllocator, requests: Sequence[Request],
             apply: Callable[[Request, Allocation], None]) -> None:
    """What the step did before requests were batched: each one asked alone after the last was recorded."""
    for req in requests:
        apply(req, allocator.select(req.grads, req.count, req.pool, req.stream))


def _dependent_requests(batched: bool, hints: tuple[float, float, float] = (0.5, 0.5, 0.5), **limits: int,
                        ) -> tuple[list[tuple[str, bool, dict[str, torch.Tensor]]], dict, int, dict]:
    """t's new coordinates, u's forced overlap (u's gradient is largest where t takes), u's new ones."""
    grads_t, masks = _setup(12)
    shapes = {n: g.shape for n, g in grads_t.items() if g is not None}
    gen = torch.Generator().manual_seed(5)
    grads_u: dict[str, torch.Tensor | None] = {n: torch.randn(s, generator=gen) for n, s in shapes.items()}
    allocator = TopKAllocator(list(shapes), shapes, dict.fromkeys(shapes, torch.float32), few_syncs=True, **limits)
    allocator.hints = dict(zip(("t", "u/overlap", "u"), hints))
    picked: list[tuple[str, bool, dict[str, torch.Tensor]]] = []

    def apply(req: Request, alloc: Allocation) -> None:
        masks.add(req.owner, alloc.index, fresh=req.fresh, total=alloc.count)
        picked.append((req.owner, req.fresh, dict(alloc.index)))

    probe = TopKAllocator(list(shapes), shapes, dict.fromkeys(shapes, torch.float32))
    for name, flat in probe.select(grads_t, 300, masks.unassigned(), "t").index.items():  # where t will take
        grads_u[name].view(-1)[flat] = 50.0  # type: ignore[union-attr]
    requests = [Request(grads_t, 300, masks.unassigned(), "t", "t"),
                Request(grads_u, 200, masks.owned_by_others("u"), "u/overlap", "u", fresh=False),
                Request(grads_u, 250, masks.unassigned(), "u", "u")]
    with HostSyncs() as syncs:
        (allocator.select_all if batched else partial(_in_turn, allocator))(requests, apply)
    return picked, dict(allocator.hints), syncs.count, {t: masks.cpu(t) for t in ("t", "u")}


def test_a_batch_of_dependent_requests_syncs_once_and_answers_as_in_turn() -> None:
    """u's forced overlap must find what t took a moment before and u's new coordinates must avoid
    it, both only through the batch's device-side claims: the answers, hints and masks are those of
    the requests asked one by one, in one host sync instead of three."""
    batched, hints, count, masks = _dependent_requests(True)
    in_turn, hints_seq, count_seq, masks_seq = _dependent_requests(False)
    assert count == 1 and count_seq == 3, (count, count_seq)
    assert hints == hints_seq
    overlap = batched[1][2]
    assert sum(i.numel() for i in overlap.values()) == 200
    assert all(bool(masks["t"][n].view(-1)[i].all()) for n, i in overlap.items())  # all taken from t, just now
    for (owner, fresh, got), (_, _, want) in zip(batched, in_turn, strict=True):
        assert got.keys() == want.keys() and all(torch.equal(got[n], want[n]) for n in want), (owner, fresh)
    assert all(torch.equal(masks[t][n], masks_seq[t][n]) for t in masks for n in masks[t])


@pytest.mark.parametrize(("hints", "limits"), [
    ((0.5, 1e9, 0.5), {}),  # u's overlap gathers nothing: u's requests asked one by one
    ((0.5, 0.5, 0.01), {"gather_factor": 2, "gather_min": 0}),  # u's new ones gather too many: pruned
    ((0.0, 0.5, 0.5), {}),  # t has no hint yet: every request one by one
])
def test_a_batch_falls_back_in_turn_from_the_first_unsettled_request(hints: tuple, limits: dict) -> None:
    batched, hints_b, count, masks = _dependent_requests(True, hints, **limits)
    in_turn, hints_seq, _, masks_seq = _dependent_requests(False, hints, **limits)
    assert count > 1 and hints_b == hints_seq
    for (owner, fresh, got), (_, _, want) in zip(batched, in_turn, strict=True):
        assert got.keys() == want.keys() and all(torch.equal(got[n], want[n]) for n in want), (owner, fresh)
    assert all(torch.equal(masks[t][n], masks_seq[t][n]) for t in masks for n in masks[t])


def _dpt_run(tasks: int, few_syncs: bool, **options: Any) -> tuple[DPTResult, list[int], list[int]]:
    """16 steps (8 growth, 8 frozen) on one repeated batch with a small lr, so that every hint settles
    once it exists; per step: host syncs in the selection and in the whole step (``to(cpu)`` left out:
    on the CPU device it stands for host-to-device copies, moving the batch to the device for one)."""
    losses = dict(list(TASKS3.items())[:tasks])
    kwargs = {"scope": r"^trunk\.", "lr": 1e-3, "allocation": dict.fromkeys(losses, 0.1), "progress": False,
              **options}
    trainer = DPTTrainer(TinyNet(width=96), losses, **kwargs)
    assert isinstance(trainer.allocator, TopKAllocator)
    trainer.allocator.few_syncs = few_syncs  # True: the device path (what cuda takes), on the CPU
    counting = CountingAllocator(trainer.allocator, ignore=("to(cpu)",))
    trainer.allocator = counting
    step, selection, total = trainer._train_step, [], []

    def counted_step(batch: Any) -> StepInfo:
        counting.syncs = 0
        with HostSyncs() as syncs:
            info = step(batch)
        selection.append(counting.syncs)
        total.append(syncs.count - syncs.calls["to(cpu)"])
        return info

    trainer._train_step = counted_step  # type: ignore[method-assign]
    return trainer.fit(make_batches(1) * 4, epochs=4), selection, total


@pytest.mark.parametrize(("tasks", "options"), [
    (2, {}), (3, {}), (2, {"forced_overlap": 0.3}), (3, {"forced_overlap": 0.3, "order": "rotate"}),
    (3, {"outside": "freeze"}), (2, {"outside": "shared"}),
], ids=["2tasks", "3tasks", "2tasks-overlap", "3tasks-overlap-rotate", "3tasks-freeze", "2tasks-shared"])
def test_a_dpt_step_syncs_once_in_the_selection_whatever_the_number_of_tasks(tasks: int, options: dict) -> None:
    """On the device path a growth step's selection makes one host sync for all tasks (forced overlap
    included), and the masks and materials are those of the CPU path bit for bit. The whole step
    makes one more, the ``tolist`` of the step's losses, and nothing else: 2 per growth step, 1 per
    frozen step. Under ``outside="shared"`` a task's forward reads the previous task's update, so
    its selection waits for it: one sync per task there. (The first request of each stream has no
    hint yet and takes the radix selection: step 1, and step 2 for the forced overlap's streams.)"""
    result, selection, total = _dpt_run(tasks, True, **options)
    reference, *_ = _dpt_run(tasks, False, **options)
    per_turn = tasks if options.get("outside") == "shared" else 1
    hinted = 2 if "forced_overlap" in options else 1
    assert len(selection) == 16 and result.record["schedule"]["growth_steps"] == 8
    assert min(selection[:hinted]) > per_turn  # radix selections
    assert selection[hinted:8] == [per_turn] * (8 - hinted), selection
    assert selection[8:] == [0] * 8  # frozen: nothing to select
    assert [t - s for t, s in zip(total, selection)] == [1] * 16, total  # the losses' tolist
    for task in result.tasks:
        for name, mask in reference.masks[task].items():
            assert torch.equal(result.masks[task][name], mask), (task, name)
        for name, value in reference.materials[task].items():
            assert bits_equal(result.materials[task][name], value), (task, name)
