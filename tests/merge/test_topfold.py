"""The global top-K folded into the merge pass (merge/topfold.py) writes the bytes of the exact
selection passes, for every tie rule, dtype, masks, ties at the threshold and sharded outputs; a
sample that misleads the bracket makes the merge run again exactly (never a wrong output)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from mergekit_dpt.merge import folding, selection, topfold, write_merge
from mergekit_dpt.merge import pipeline as merge_pipeline
from tests.helpers import perturb, random_model, write

SHAPES = {"a.embed.weight": (64, 48), "b.layers.0.mlp.weight": (48, 40), "c.norm.weight": (48,),
          "d.head.weight": (56, 48)}
CASES: list[tuple[str, dict[str, Any]]] = [
    ("ties", {"k": 20}),  # exact-count tie quotas and the folded majority sign together
    ("ties", {"k": 30, "disjoint": "sum", "weights": [1.0, 0.5], "rule": "ties_reference"}),
    ("ties", {"k": 20, "rule": "exact_ge", "masks": True, "dtype": "bfloat16"}),
    ("ties", {"k": 20, "rule": "strict_gt", "inputs": "float16"}),
    ("sparse", {"k": 10}),
    ("sparse", {"k": 5, "overlap": "mean", "masks": True}),
    ("localize_stitch", {}),
    ("ties", {"k": 20, "ties": True}),  # many magnitudes equal to the threshold
    ("ties", {"k": 20, "shard": "20KB"}),
]


@pytest.fixture
def small(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    monkeypatch.setattr(selection, "CHUNK", 64)
    monkeypatch.setattr(merge_pipeline, "PIECE_NUMEL", 512)
    monkeypatch.setattr(topfold, "STEP", 2)  # sample half of these small scopes
    monkeypatch.setattr(topfold, "RUN", 16)
    monkeypatch.setattr(topfold, "MIN_SAMPLE", 64)


def _inputs(folder: Path, dtype: torch.dtype, ties: bool) -> tuple[Path, list[Path], dict[str, Path]]:
    base = {k: v.to(dtype) for k, v in random_model(3, SHAPES).items()}
    base["e.steps"] = torch.arange(5)
    fts = []
    for i in (1, 2):
        ft = perturb(base, i, scale=0.05)
        if ties:  # deltas on a coarse grid: thousands of equal magnitudes around any threshold
            ft = {k: (base[k] + ((v - base[k]) * 64).round() / 64) if v.is_floating_point() else v
                  for k, v in ft.items()}
        fts.append(write(folder / f"ft{i}.safetensors", {k: v.to(dtype) if v.is_floating_point() else v
                                                          for k, v in ft.items()}))
    gen = torch.Generator().manual_seed(11)
    masks = {f"ft{i}": write(folder / f"mask{i}.safetensors",
                             {k: torch.rand(s, generator=gen) < 0.6 for k, s in SHAPES.items()}) for i in (1, 2)}
    return write(folder / "base.safetensors", base), fts, masks


def _merge(folder: Path, monkeypatch: pytest.MonkeyPatch, fold: str, method: str, params: dict[str, Any],
           base: Path, fts: list[Path], shard: str | None) -> list[bytes]:
    monkeypatch.setenv("MERGEKIT_DPT_FOLD", fold)
    out = folder / (f"out-{fold}" if shard else f"out-{fold}.safetensors")
    summary = write_merge(method, base, fts, out, max_shard_size=shard, **params)
    return [Path(f).read_bytes() for f in summary.output]


def _spy(monkeypatch: pytest.MonkeyPatch) -> dict[str, int]:
    seen = {"resolved": 0, "redone": 0, "held": 0}
    resolve, redo = topfold.TopKFold.resolve, folding._redo

    def spy_resolve(self: topfold.TopKFold, held: Any, order: list[str]) -> Any:
        seen["held"] += held.count
        found = resolve(self, held, order)
        seen["resolved"] += found is not None
        return found

    def spy_redo(merger: Any) -> Any:
        seen["redone"] += 1
        return redo(merger)

    monkeypatch.setattr(topfold.TopKFold, "resolve", spy_resolve)
    monkeypatch.setattr(folding, "_redo", spy_redo)
    return seen


@pytest.mark.parametrize(("method", "params"), CASES, ids=[f"{m}-{i}" for i, (m, _) in enumerate(CASES)])
def test_folded_topk_writes_the_bytes_of_the_exact_passes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, small: None, method: str, params: dict[str, Any],
) -> None:
    params = dict(params)
    dtype = torch.float16 if params.pop("inputs", None) == "float16" else torch.float32
    base, fts, masks = _inputs(tmp_path, dtype, params.pop("ties", False))
    shard = params.pop("shard", None)
    if params.pop("masks", False):
        params["masks"] = masks
    seen = _spy(monkeypatch)
    folded = _merge(tmp_path, monkeypatch, "1", method, params, base, fts, shard)
    assert seen["resolved"] == 1 and seen["redone"] == 0 and seen["held"] > 0
    assert folded == _merge(tmp_path, monkeypatch, "0", method, params, base, fts, shard)
    if method == "ties":
        assert folded == _merge(tmp_path, monkeypatch, "sign", method, params, base, fts, shard)


@pytest.mark.parametrize("side", ["low", "high"])
def test_a_misleading_sample_merges_again_exactly(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, small: None, side: str,
) -> None:
    """A sample that places the bracket wholly above (or below) the threshold: the fold notices after
    the pass and the merge is done again with the exact selections, over the provisional output."""
    base, fts, _ = _inputs(tmp_path, torch.float32, False)
    bracket = topfold._bracket

    def misled(keys: torch.Tensor, runs: torch.Tensor, p: float, kdtype: torch.dtype) -> Any:
        found = bracket(keys, runs, p, kdtype)
        assert found is not None
        lo, hi = found
        return (hi, hi + (hi - lo)) if side == "low" else (max(1, lo - (hi - lo)), lo)

    monkeypatch.setattr(topfold, "_bracket", misled)
    seen = _spy(monkeypatch)
    folded = _merge(tmp_path, monkeypatch, "1", "ties", {"k": 20}, base, fts, None)
    assert seen["resolved"] == 0 and seen["redone"] == 1
    assert folded == _merge(tmp_path, monkeypatch, "0", "ties", {"k": 20}, base, fts, None)


def test_a_held_set_past_its_cap_merges_again_exactly(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, small: None,
) -> None:
    base, fts, _ = _inputs(tmp_path, torch.float32, False)
    monkeypatch.setattr(folding, "HELD_CAP", 10)
    seen = _spy(monkeypatch)
    folded = _merge(tmp_path, monkeypatch, "1", "sparse", {"k": 10}, base, fts, None)
    assert seen["redone"] == 1
    assert folded == _merge(tmp_path, monkeypatch, "0", "sparse", {"k": 10}, base, fts, None)


def test_tied_weights_fold_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, small: None) -> None:
    """torch files with a tied embedding and head: the alias is merged once, patched under both names."""
    shared = torch.randn(64, 48)
    base = {"embed.weight": shared, "head.weight": shared, "mid.weight": torch.randn(48, 40)}
    torch.save(base, tmp_path / "base.pt")
    fts = []
    for i in (1, 2):
        tied = perturb({"embed.weight": shared, "mid.weight": base["mid.weight"]}, i, scale=0.05)
        torch.save({**tied, "head.weight": tied["embed.weight"]}, tmp_path / f"ft{i}.pt")
        fts.append(tmp_path / f"ft{i}.pt")
    seen = _spy(monkeypatch)
    folded = _merge(tmp_path, monkeypatch, "1", "ties", {"k": 20}, tmp_path / "base.pt", fts, None)
    assert seen["resolved"] == 1 and seen["redone"] == 0
    assert folded == _merge(tmp_path, monkeypatch, "0", "ties", {"k": 20}, tmp_path / "base.pt", fts, None)


@pytest.mark.parametrize("gap", [4, 1 << 16])
def test_patches_land_where_they_belong(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, gap: int) -> None:
    """CheckpointWriter.patch: scattered entries (one or many read-modify-write spans) and one run."""
    from mergekit_dpt.io import CheckpointWriter, TensorInfo, open_checkpoint, shardfile

    monkeypatch.setattr(shardfile, "SCATTER_GAP", gap)
    values = {"a": torch.randn(1000), "b": torch.randn(30, 7).to(torch.bfloat16)}
    specs = [TensorInfo(k, tuple(v.shape), v.dtype) for k, v in values.items()]
    expected = {k: v.clone().reshape(-1) for k, v in values.items()}
    with CheckpointWriter(tmp_path / "out.safetensors", specs) as writer:
        for k, v in values.items():
            writer.write(k, v)
        where = torch.tensor([917, 3, 4, 5, 400, 999, 0])
        writer.patch("a", where, torch.arange(7, dtype=torch.float32))
        expected["a"][where] = torch.arange(7, dtype=torch.float32)
        writer.patch("b", torch.arange(20, 40), torch.ones(20, dtype=torch.bfloat16))
        expected["b"][20:40] = 1
    with open_checkpoint(tmp_path / "out.safetensors") as out:
        for k, v in expected.items():
            assert torch.equal(out.get_tensor(k).reshape(-1), v)


def test_the_sample_is_capped_and_the_output_stays_exact(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, small: None,
) -> None:
    """Past SAMPLE_MAX * STEP coordinates the sample keeps about SAMPLE_MAX of them per task (its
    memory stays flat in model size): a sparser sample, a wider bracket, the same bytes."""
    assert topfold.sample_step(10) == topfold.STEP
    assert topfold.sample_step(topfold.SAMPLE_MAX * topfold.STEP * 5) == topfold.STEP * 5
    base, fts, _ = _inputs(tmp_path, torch.float32, False)
    sizes: list[int] = []
    sample = topfold._sample

    def spy(inputs: Any, tasks: list[int], kdtype: torch.dtype) -> Any:
        found = sample(inputs, tasks, kdtype)
        sizes.extend(int(found[t][0].numel()) for t in tasks)
        return found

    monkeypatch.setattr(topfold, "_sample", spy)
    seen = _spy(monkeypatch)
    full = _merge(tmp_path, monkeypatch, "1", "ties", {"k": 20}, base, fts, None)
    uncapped = list(sizes)
    monkeypatch.setattr(topfold, "SAMPLE_MAX", 1200)  # the scope: 7,728 coordinates, so a step of 7
    monkeypatch.setattr(topfold, "MIN_SAMPLE", 16)
    sizes.clear()
    capped = _merge(tmp_path, monkeypatch, "1", "ties", {"k": 20}, base, fts, None)
    assert all(c < u for c, u in zip(sizes, uncapped)) and seen["redone"] == 0
    assert capped == full == _merge(tmp_path, monkeypatch, "0", "ties", {"k": 20}, base, fts, None)
