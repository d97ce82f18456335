"""DPT and the exact top-K on a CUDA device (skipped without one; benchmarks/gpu_check.sh runs it)."""

from __future__ import annotations

import pytest
import torch

from mergekit_dpt.dpt import DPTTrainer
from mergekit_dpt.dpt.masks import MaskSet
from mergekit_dpt.dpt.topk import TopKAllocator
from mergekit_dpt.select import select_topk
from tests.dpt.dpthelpers import TinyNet, bits_equal, dataset, loss_a, loss_b

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def test_trainer_on_cuda_keeps_theta0_outside_the_masks() -> None:
    model = TinyNet()
    trainer = DPTTrainer(model, {"a": loss_a, "b": loss_b}, scope=r"^trunk\.", allocation={"a": 0.4, "b": 0.4},
                         forced_overlap=0.1, lr=0.01, device="cuda", progress=False)
    loader = torch.utils.data.DataLoader(dataset(64, seed=1), batch_size=16)
    result = trainer.fit({"a": loader, "b": loader}, epochs=2)
    assert all(p.device.type == "cuda" for c in trainer.copies.values() for p in c.module.parameters())
    assert result.record["mask_sizes"] == result.record["schedule"]["budgets"]
    for task in ("a", "b"):
        for name, mask in result.masks[task].items():
            value, base = result.materials[task][name], result.base[name]
            assert bits_equal(value[~mask], base[~mask]), (task, name)  # bit for bit outside M_t


@pytest.mark.parametrize("count", [1, 50, 5000])
def test_allocator_on_cuda_equals_select_topk(count: int) -> None:
    gen = torch.Generator().manual_seed(0)
    grads = {"a": torch.randn(300, 40, generator=gen), "b": torch.randn(700, generator=gen).round()}  # ties
    shapes = {n: g.shape for n, g in grads.items()}
    masks = MaskSet(("t",), shapes, torch.device("cuda"))
    allocator = TopKAllocator(list(grads), shapes, {n: g.dtype for n, g in grads.items()})
    for hint in (0.0, 1.5):  # the radix path, then the hinted gather
        allocator.hints = {"t": hint}
        got = allocator.select({n: g.cuda() for n, g in grads.items()}, count, masks.unassigned(), "t")
        expected = select_topk(grads, count=count)
        for name, g in grads.items():
            want = torch.nonzero(expected.mask(name, g).reshape(-1)).reshape(-1)
            have = got.index.get(name, torch.empty(0, dtype=torch.int64)).cpu()
            assert torch.equal(have, want), (hint, name)
