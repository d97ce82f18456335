"""Large tensors merged in pieces, and the TIES majority sign folded into the merge pass, write the
same bytes as whole tensors and a sign pass of their own; an interrupted merge leaves no file."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from mergekit_dpt.io import CheckpointWriter, open_checkpoint
from mergekit_dpt.merge import engine, selection, write_merge
from mergekit_dpt.merge import pipeline as merge_pipeline
from tests.helpers import perturb, random_model, write

SHAPES = {"a.embed.weight": (48, 40), "b.layers.0.mlp.weight": (40, 24), "c.norm.weight": (40,),
          "d.head.weight": (36, 40)}
CASES: list[tuple[str, dict[str, Any]]] = [
    ("task_arithmetic", {"lam": 0.7}),
    ("linear", {"weights": [0.3, 0.7]}),
    ("ties", {"k": 20}),  # global top-K with its exact-count tie quotas, and the majority sign
    ("ties", {"k": 30, "disjoint": "sum", "weights": [1.0, 0.5]}),
    ("sparse", {"k": 10}),
    ("task_arithmetic", {"masks": True}),
    ("ties", {"k": 20, "masks": True, "dtype": "bfloat16"}),
    ("ties", {"k": 20, "scope": "tensor"}),  # per-tensor top-K: whole tensors, never pieces
    ("localize_stitch", {}),
    ("consensus", {}),
]
MODES = {"pieces": ("1", "1", "1"), "whole": ("0", "0", "0"), "pieces-seq": ("0", "1", "0"),
         "whole-pipelined": ("1", "0", "1")}  # (MERGEKIT_DPT_PIPELINE, _PIECES, _FOLD)


@pytest.fixture
def small_pieces(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    monkeypatch.setattr(selection, "CHUNK", 64)
    monkeypatch.setattr(merge_pipeline, "PIECE_NUMEL", 256)  # the 1920-entry tensors come in 8 pieces


def _inputs(folder: Path, dtype: torch.dtype = torch.float32) -> tuple[Path, list[Path], dict[str, Path]]:
    base = {k: v.to(dtype) for k, v in random_model(3, SHAPES).items()}
    base["e.steps"] = torch.arange(5)
    fts = [write(folder / f"ft{i}.safetensors", perturb(base, i, scale=0.05)) for i in (1, 2)]
    gen = torch.Generator().manual_seed(11)
    masks = {f"ft{i}": write(folder / f"mask{i}.safetensors",
                             {k: torch.rand(s, generator=gen) < 0.4 for k, s in SHAPES.items()}) for i in (1, 2)}
    return write(folder / "base.safetensors", base), fts, masks


def _outputs(folder: Path, monkeypatch: pytest.MonkeyPatch, method: str, params: dict[str, Any],
             base: Path, fts: list[Path], modes: dict[str, tuple[str, str, str]] = MODES,
             shard: str | None = None) -> dict[str, list[bytes]]:
    written = {}
    for mode, (pipeline, pieces, fold) in modes.items():
        for name, value in (("PIPELINE", pipeline), ("PIECES", pieces), ("FOLD", fold)):
            monkeypatch.setenv(f"MERGEKIT_DPT_{name}", value)
        out = folder / (f"out-{mode}" if shard else f"out-{mode}.safetensors")
        summary = write_merge(method, base, fts, out, max_shard_size=shard, **params)
        written[mode] = [Path(f).read_bytes() for f in summary.output]
    return written


@pytest.mark.parametrize(("method", "params"), CASES, ids=[f"{m}-{i}" for i, (m, _) in enumerate(CASES)])
def test_pieces_and_folded_sign_write_the_bytes_of_whole_tensors(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, small_pieces: None, method: str, params: dict[str, Any],
) -> None:
    base, fts, masks = _inputs(tmp_path)
    params = dict(params)
    if params.pop("masks", False):
        params["masks"] = masks
    parts: list[int] = []
    original = CheckpointWriter.write_part
    monkeypatch.setattr(CheckpointWriter, "write_part",
                        lambda self, name, flat, start: (parts.append(start), original(self, name, flat, start))[1])
    written = _outputs(tmp_path, monkeypatch, method, params, base, fts)
    assert all(w == written["whole"] for w in written.values())
    per_tensor = params.get("scope") == "tensor"
    pieces = sum(-(-torch.Size(s).numel() // 256) for s in SHAPES.values() if torch.Size(s).numel() > 256)
    assert len(parts) == (0 if per_tensor else 2 * pieces)  # two of the modes merge in pieces


def test_bfloat16_inputs_and_a_sharded_output_in_pieces(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, small_pieces: None,
) -> None:
    base, fts, _ = _inputs(tmp_path, torch.bfloat16)
    for method, params in (("ties", {"k": 20}), ("task_arithmetic", {"dtype": "float32"})):
        written = _outputs(tmp_path, monkeypatch, method, params, base, fts, shard="6KB",
                           modes={"pieces": MODES["pieces"], "whole": MODES["whole"]})
        assert len(written["pieces"]) >= 3  # shards + the index
        assert written["pieces"] == written["whole"]


def _cancelling(folder: Path, sign: float) -> tuple[Path, list[Path], torch.Tensor]:
    """Deltas that cancel exactly at chosen entries, a base with -0.0 and +0.0, majority ``sign``."""
    gen = torch.Generator().manual_seed(5)
    shapes = {"a.w": (40, 32), "b.w": (24, 32), "c.w": (64,)}
    base = {k: torch.randint(-64, 64, s, generator=gen).float() / 64 for k, s in shapes.items()}
    d1 = {k: sign * (torch.randint(0, 32, s, generator=gen).float() / 64 + 0.25) for k, s in shapes.items()}
    d2 = {k: sign * (torch.randint(0, 16, s, generator=gen).float() / 64) for k, s in shapes.items()}
    cancel = torch.zeros(shapes["a.w"], dtype=torch.bool)
    cancel.view(-1)[::37] = True
    d1["a.w"][cancel] = sign  # the largest delta of task 1: always kept by its top-K
    d2["a.w"][cancel] = -2 * sign  # weight 0.5: w2 * d2 = -d1, an exact cancellation
    base["b.w"].view(-1)[:20] = -0.0  # unchanged entries on a -0.0 base: the sign of a zero decides
    base["b.w"].view(-1)[20:40] = 0.0
    for d in (d1, d2):
        d["b.w"].view(-1)[:40] = 0.0
    fts = [write(folder / f"c{i}.safetensors", {k: base[k] + d[k] for k in shapes}) for i, d in enumerate((d1, d2))]
    return write(folder / "cbase.safetensors", base), fts, cancel


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_folded_majority_sign_equals_its_own_pass_on_exact_cancellations(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, small_pieces: None, sign: float,
) -> None:
    base, fts, cancel = _cancelling(tmp_path, sign)
    passes: list[str] = []
    patched: dict[str, list[int]] = {}
    patch = CheckpointWriter.patch
    monkeypatch.setattr(CheckpointWriter, "patch", lambda self, name, at, values: (
        patched.setdefault(name, []).extend(at.tolist()), patch(self, name, at, values))[1])
    original = engine.TensorMerger.majority_contribution
    monkeypatch.setattr(engine.TensorMerger, "majority_contribution",
                        lambda self, key: (passes.append(key), original(self, key))[1])
    params = {"k": 60, "weights": [1.0, 0.5], "lam": 1.0}
    written = _outputs(tmp_path, monkeypatch, "ties", params, base, fts, shard="4KB",
                       modes={"fold": MODES["pieces"], "fold-whole": ("1", "0", "1"), "pass": MODES["whole"]})
    assert written["fold"] == written["pass"] == written["fold-whole"]
    assert len(passes) == 3  # only the two-pass mode read every tensor for the sign
    with open_checkpoint(tmp_path / "out-fold") as out, open_checkpoint(base) as b:
        merged, theta0 = out.get_tensor("a.w"), b.get_tensor("a.w")
    # a zero elected sum takes the majority sign (the deltas' sign here): task 1's delta (sign) agrees,
    # and the disjoint mean divides by the agreeing weight 1.0; a provisional sign would leave theta0
    assert torch.equal(merged[cancel], theta0[cancel] + sign)
    assert sorted(patched["a.w"]) == sorted(2 * torch.nonzero(cancel.view(-1)).view(-1).tolist())  # 2 fold modes
    assert set(range(20)) <= set(patched["b.w"])  # unchanged entries on a -0.0 base take the sign of a zero
    assert set(range(20, 40)) <= set(patched["b.w"])  # and +0.0 ones (kept, whatever they give)


def test_an_interrupted_merge_in_pieces_leaves_the_old_output_and_no_temp(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, small_pieces: None,
) -> None:
    base, fts, _ = _inputs(tmp_path)
    out = tmp_path / "merged.safetensors"
    write_merge("ties", base, fts, out, k=20)
    before = out.read_bytes()
    calls: list[int] = []
    original = CheckpointWriter.write_part

    def failing(self: CheckpointWriter, name: str, flat: torch.Tensor, start: int) -> None:
        calls.append(start)
        if len(calls) == 10:
            raise KeyboardInterrupt  # as a Ctrl-C in the middle of a tensor
        original(self, name, flat, start)

    monkeypatch.setattr(CheckpointWriter, "write_part", failing)
    with pytest.raises(KeyboardInterrupt):
        write_merge("ties", base, fts, out, k=30)
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []
    monkeypatch.setattr(CheckpointWriter, "patch", lambda *a: (_ for _ in ()).throw(OSError(28, "No space")))
    monkeypatch.setattr(CheckpointWriter, "write_part", original)
    cbase, cfts, _ = _cancelling(tmp_path, -1.0)  # entries to patch after the last tensor
    with pytest.raises(Exception, match="No space"):
        write_merge("ties", cbase, cfts, tmp_path / "new.safetensors", k=60, weights=[1.0, 0.5])
    assert not (tmp_path / "new.safetensors").exists()
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_a_base_less_linear_merge_in_pieces(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                            small_pieces: None) -> None:
    base, fts, _ = _inputs(tmp_path)
    written = {}
    parts: list[int] = []
    original = CheckpointWriter.write_part
    monkeypatch.setattr(CheckpointWriter, "write_part",
                        lambda self, name, flat, start: (parts.append(start), original(self, name, flat, start))[1])
    for mode, pieces in (("pieces", "1"), ("whole", "0")):
        monkeypatch.setenv("MERGEKIT_DPT_PIECES", pieces)
        out = tmp_path / f"nobase-{mode}.safetensors"
        write_merge("linear", None, [base, *fts], out, weights=[0.2, 0.3, 0.5])
        written[mode] = out.read_bytes()
    assert written["pieces"] == written["whole"]
    assert len(parts) == 8 + 4 + 6  # the three tensors above 256 entries, in pieces, once
