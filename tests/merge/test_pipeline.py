"""The pipelined merge pass (read ahead, compute, write behind) writes the same bytes as the sequential one."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from mergekit_dpt.merge import engine, write_merge
from mergekit_dpt.merge.pipeline import Schedule, pipeline_enabled
from tests.helpers import perturb, random_model, write

SHAPES = {  # three "big" tensors (two of them adjacent in name order) and small ones between
    "a.embed.weight": (48, 40), "b.head.weight": (48, 40), "c.layers.0.attn.weight": (12, 12),
    "c.layers.0.norm.weight": (12,), "d.layers.1.mlp.weight": (40, 48), "e.norm.weight": (12,),
}
CASES: list[tuple[str, dict[str, Any]]] = [
    ("task_arithmetic", {"lam": 0.7}),
    ("ties", {"k": 20, "scope": "tensor"}),
    ("ties", {"k": 20}),  # global top-K and the majority sign
    ("sparse", {"k": 10}),
    ("dare_ties", {"p": 0.5, "k": 30, "seed": 7}),
    ("task_arithmetic", {"masks": True}),  # DPT masks restrict each task
]


def _inputs(folder: Path) -> tuple[Path, list[Path], dict[str, Path]]:
    base = random_model(3, SHAPES)
    base["f.steps"] = torch.arange(5)  # not floating: copied from the base
    fts = [write(folder / f"ft{i}.safetensors", perturb(base, i, scale=0.05)) for i in (1, 2)]
    gen = torch.Generator().manual_seed(11)
    masks = {}
    for i in (1, 2):
        mask = {k: torch.rand(s, generator=gen) < 0.4 for k, s in SHAPES.items()}
        masks[f"ft{i}"] = write(folder / f"mask{i}.safetensors", mask)
    return write(folder / "base.safetensors", base), fts, masks


@pytest.mark.parametrize(("method", "params"), CASES, ids=[f"{m}-{i}" for i, (m, _) in enumerate(CASES)])
@pytest.mark.parametrize("cap", [None, 1000])  # automatic, or every tensor above 1000 entries "big"
def test_pipelined_and_sequential_merges_write_the_same_bytes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, method: str, params: dict[str, Any], cap: int | None,
) -> None:
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")  # the provenance date: not a second apart
    monkeypatch.setattr(engine, "ASYNC_NUMEL", cap)
    base, fts, masks = _inputs(tmp_path)
    params = dict(params)
    if params.pop("masks", False):
        params["masks"] = masks
    written = {}
    for mode in ("1", "0"):
        monkeypatch.setenv("MERGEKIT_DPT_PIPELINE", mode)
        assert pipeline_enabled() is (mode == "1")
        out = tmp_path / f"out{mode}.safetensors"
        write_merge(method, base, fts, out, **params)
        written[mode] = out.read_bytes()
    assert written["1"] == written["0"]
    assert len(written["1"]) > 4 * sum(torch.Size(s).numel() for s in SHAPES.values())


def test_schedule_gives_neighbours_different_buffers_and_keeps_every_tensor() -> None:
    keys = ["a", "b", "c", "d", "e", "f", "g"]
    numels = [100, 100, 5, 100, 5, 5, 100]
    plan = Schedule(keys, numels, units=3, overlap=True, cap=10)
    assert sorted(plan.keys) == keys
    big = {k for k, n in zip(keys, numels) if n > 10}
    slots = [plan.slot(i) for i in range(len(keys))]
    for i in range(len(keys) - 1):
        both_big = plan.keys[i] in big and plan.keys[i + 1] in big
        assert not both_big  # a small tensor was moved between "a" and "b"
        assert plan.can_read_ahead(i) and slots[i] != slots[i + 1]
    assert {s for k, s in zip(plan.keys, slots) if k in big} == {"big"}
    assert not plan.can_read_ahead(len(keys) - 1)


def test_schedule_without_overlap_is_name_order_one_slot() -> None:
    plan = Schedule(["a", "b", "c"], [100, 5, 5], units=3, overlap=False)
    assert plan.keys == ["a", "b", "c"]
    assert all(plan.slot(i) == "big" and not plan.can_read_ahead(i) for i in range(3))


def test_default_cap_keeps_small_slots_near_two_largest_tensors() -> None:
    numels = [1 << 26, 1 << 23, 1 << 22, 1 << 10]
    plan = Schedule(["w", "x", "y", "z"], numels, units=4, overlap=True)
    big = [k for i, k in enumerate(plan.keys) if plan.slot(i) == "big"]
    assert big == ["w"]  # the cap is (1 << 26) / 4 entries: 2 small slots x 4 buffers = 2 x the largest
    small = Schedule(["x", "y"], [1 << 23, 1 << 22], units=4, overlap=True)
    assert [small.slot(0), small.slot(1)] == ["big", "s0"]  # up to MIN_CAP entries always double-buffered



@pytest.mark.parametrize("method", ["task_arithmetic", "ties"])
def test_bfloat16_inputs_computed_in_float32_give_the_same_bytes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, method: str,
) -> None:
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    monkeypatch.setattr(engine, "ASYNC_NUMEL", 1000)
    base = {k: v.to(torch.bfloat16) for k, v in random_model(4, SHAPES).items()}
    fts = [write(tmp_path / f"b{i}.safetensors", perturb(base, i, scale=0.05)) for i in (1, 2)]
    base_path = write(tmp_path / "bbase.safetensors", base)
    written = {}
    for mode in ("1", "0"):
        monkeypatch.setenv("MERGEKIT_DPT_PIPELINE", mode)
        write_merge(method, base_path, fts, tmp_path / f"out{mode}.safetensors")
        written[mode] = (tmp_path / f"out{mode}.safetensors").read_bytes()
    assert written["1"] == written["0"]
