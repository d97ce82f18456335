"""Host syncs of the per-step selection: one per request on the device path, whatever the number of
tensors (counted on the CPU with :class:`tests.dpt.syncs.HostSyncs`, which sees what would wait on a GPU)."""

from __future__ import annotations

import torch

from mergekit_dpt.dpt.masks import MaskSet
from mergekit_dpt.dpt.topk import TopKAllocator
from mergekit_dpt.select import select_topk
from tests.dpt.syncs import HostSyncs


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
