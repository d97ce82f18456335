"""DPT and the exact top-K on a CUDA device (skipped without one; benchmarks/gpu_check.sh runs it).

Every path of the trainer is run on ``cuda``: the copies, masks and reset (:func:`test_trainer_on_cuda_...`),
the gradient probe of ``allocation="auto"``, forced overlap, every outside-scope policy, joint reasoning,
PCGrad / CAGrad joint training, an interrupted and resumed run, the FSDP path (a world of one rank over
nccl) and the allocator's gather and radix paths. A GPU's float kernels differ from the CPU's, so the
checks are the invariants that hold bit for bit on any device (budgets, Theta_0 outside the masks,
covered coordinates unchanged, resume equal to an uninterrupted run) and, for the selection, equality
with ``select_topk`` on the same values.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mergekit_dpt.dpt import CAGrad, DPTResult, DPTTrainer, PCGrad, StepInfo, joint_reasoning, mtl_train
from mergekit_dpt.dpt.masks import MaskSet
from mergekit_dpt.dpt.topk import TopKAllocator
from mergekit_dpt.select import select_topk
from tests.dpt.dpthelpers import TASKS2, TASKS3, TinyNet, bits_equal, dataset, loss_a, loss_b, make_batches

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def _loader() -> torch.utils.data.DataLoader:
    return torch.utils.data.DataLoader(dataset(64, seed=1), batch_size=16)


def _trainer(**options: object) -> DPTTrainer:
    kwargs: dict = {"scope": r"^trunk\.", "allocation": {"a": 0.4, "b": 0.4}, "forced_overlap": 0.1, "lr": 0.01,
                    "device": "cuda", "progress": False, **options}
    return DPTTrainer(TinyNet(), {"a": loss_a, "b": loss_b}, **kwargs)


def _check_outside_masks(result: DPTResult) -> None:
    assert result.record["mask_sizes"] == result.record["schedule"]["budgets"]
    for task in result.tasks:
        for name, mask in result.masks[task].items():
            value, base = result.materials[task][name], result.base[name]
            assert value.device.type == "cpu" and mask.device.type == "cpu"  # brought back
            assert bits_equal(value[~mask], base[~mask]), (task, name)  # bit for bit outside M_t


@pytest.mark.parametrize("outside", ["own", "freeze", "shared"])
def test_trainer_on_cuda_keeps_theta0_outside_the_masks(outside: str) -> None:
    trainer = _trainer(outside=outside)
    result = trainer.fit({"a": _loader(), "b": _loader()}, epochs=2)
    assert all(p.device.type == "cuda" for c in trainer.copies.values() for p in c.module.parameters())
    assert all(m.device.type == "cuda" for masks in trainer.masks.masks.values() for m in masks.values())
    assert all(a.device.type == "cuda" for a in trainer.anchors.values())
    _check_outside_masks(result)


def test_auto_allocation_probe_on_cuda() -> None:
    result = _trainer(allocation="auto").fit({"a": _loader(), "b": _loader()}, epochs=2)
    probe = result.record["allocation_probe"]
    assert probe is not None and sum(probe["shares"].values()) <= 1.0 + 1e-12
    _check_outside_masks(result)


def test_resume_on_cuda_equals_uninterrupted(tmp_path: Path) -> None:
    reference = _trainer().fit({"a": _loader(), "b": _loader()}, epochs=2)
    state = tmp_path / "state.safetensors"

    def crash(info: StepInfo) -> None:
        if info.step == 5:
            raise RuntimeError("crash")

    with pytest.raises(RuntimeError, match="crash"):
        _trainer().fit({"a": _loader(), "b": _loader()}, epochs=2, state_path=state, state_every=2, on_step=crash)
    resumed = _trainer().fit({"a": _loader(), "b": _loader()}, epochs=2, state_path=state, state_every=2)
    for task in reference.tasks:
        for name, value in reference.materials[task].items():
            assert bits_equal(resumed.materials[task][name], value), (task, name)
        for name, mask in reference.masks[task].items():
            assert torch.equal(resumed.masks[task][name], mask), (task, name)


def test_joint_reasoning_on_cuda_keeps_covered_coordinates() -> None:
    model = TinyNet()
    result = _trainer().fit({"a": _loader(), "b": _loader()}, epochs=2)
    out = joint_reasoning(model, result.masks, lambda m, b: loss_a(m, b) + loss_b(m, b), make_batches(), epochs=2,
                          lr=1e-2, device="cuda")
    assert all(p.device.type == "cuda" for p in out.model.parameters())
    trained, before = out.state_dict(), model.state_dict()
    for name in result.masks["a"]:
        covered = result.masks["a"][name] | result.masks["b"][name]
        assert bits_equal(trained[name][covered], before[name][covered]), name
    assert out.losses[-1] < out.losses[0]


@pytest.mark.parametrize("combiner", [PCGrad(), CAGrad()], ids=["pcgrad", "cagrad"])
def test_mtl_combiners_on_cuda(combiner: object) -> None:
    result = mtl_train(TinyNet(), TASKS2, make_batches(), combiner=combiner, epochs=5, lr=1e-2,  # type: ignore[arg-type]
                       device="cuda")
    assert all(p.device.type == "cuda" for p in result.model.parameters())
    first, last = result.losses[0], result.losses[-1]
    assert last["a"] < first["a"] and last["b"] < first["b"]


@pytest.mark.parametrize("outside", ["own", "shared"])
def test_fsdp_world_of_one_on_cuda_equals_unsharded(tmp_path: Path, outside: str) -> None:
    """The FSDP path on cuda (nccl, one rank): sharded selection, local anchors, streamed materials."""
    import torch.distributed as dist

    reference = _trainer(outside=outside).fit({"a": _loader(), "b": _loader()}, epochs=2)
    dist.init_process_group("nccl", store=dist.FileStore(str(tmp_path / "store"), 1), rank=0, world_size=1)
    try:
        sharded = _trainer(outside=outside, sharding="fsdp").fit({"a": _loader(), "b": _loader()}, epochs=2)
        masks = {t: dict(sharded.masks[t]) for t in sharded.tasks}
        materials = {t: dict(sharded.materials[t]) for t in sharded.tasks}
        sharded.save(tmp_path / "out")
    finally:
        dist.destroy_process_group()
    for task in reference.tasks:
        for name, mask in reference.masks[task].items():
            assert torch.equal(masks[task][name], mask), (task, name)
        for name, value in reference.materials[task].items():
            torch.testing.assert_close(materials[task][name], value, rtol=0, atol=1e-6)
    assert sorted(p.name for p in (tmp_path / "out").glob("*.safetensors")) == \
        ["a.mask.safetensors", "a.safetensors", "b.mask.safetensors", "b.safetensors", "base.safetensors"]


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
            have = got.index.get(name, torch.empty(0, dtype=torch.int64))
            assert have.device.type == "cuda" or have.numel() == 0
            assert torch.equal(have.cpu(), want), (hint, name)


def test_allocator_on_cuda_syncs_once_per_request() -> None:
    """Gradients on cuda take the device path by themselves: one host sync per request."""
    from tests.dpt.syncs import HostSyncs

    gen = torch.Generator().manual_seed(0)
    grads = {f"w{i}": torch.randn(256, 64 + i, generator=gen).cuda() for i in range(20)}
    shapes = {n: g.shape for n, g in grads.items()}
    masks = MaskSet(("t",), shapes, torch.device("cuda"))
    allocator = TopKAllocator(list(grads), shapes, dict.fromkeys(grads, torch.float32))
    allocator.select(grads, 2000, masks.unassigned(), "t")  # no hint yet: radix selection
    with HostSyncs() as syncs:
        alloc = allocator.select(grads, 2000, masks.unassigned(), "t")
    assert alloc.gathered and syncs.count == 1, syncs.calls
    expected = select_topk({n: g.cpu() for n, g in grads.items()}, count=2000)
    for name, g in grads.items():
        want = torch.nonzero(expected.mask(name, g.cpu()).reshape(-1)).reshape(-1)
        assert torch.equal(alloc.index.get(name, torch.empty(0, dtype=torch.int64)).cpu(), want), name


@pytest.mark.parametrize("tasks", [TASKS2, TASKS3], ids=["2tasks", "3tasks"])
def test_a_dpt_step_on_cuda_syncs_once_in_the_selection(tasks: dict) -> None:
    """On cuda the trainer takes the batched device path by itself: once every request stream has a
    hint (the third step, with forced overlap), a growth step's selection, every task's forced
    overlap and new coordinates, costs one host sync (tests/dpt/test_syncs.py counts the same on
    the CPU device path, and the whole step's one more: the losses' tolist)."""
    from tests.dpt.syncs import CountingAllocator

    trainer = DPTTrainer(TinyNet(width=96), tasks, scope=r"^trunk\.", lr=1e-3, forced_overlap=0.3,
                         allocation=dict.fromkeys(tasks, 0.1), device="cuda", progress=False)
    counting = CountingAllocator(trainer.allocator)
    trainer.allocator = counting
    per_step: list[int] = []

    def on_step(info: StepInfo) -> None:
        per_step.append(counting.syncs)
        counting.syncs = 0

    result = trainer.fit(make_batches(1) * 4, epochs=4, on_step=on_step)
    assert per_step[2:8] == [1] * 6 and per_step[8:] == [0] * 8, per_step
    _check_outside_masks(result)
