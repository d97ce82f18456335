"""The analysis read in small pieces gives the counts and thresholds of whole tensors, for every input kind."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch

from mergekit_dpt.analysis import analyze
from mergekit_dpt.analysis import chunks as chunks_module
from mergekit_dpt.analysis.chunks import ChunkedSource, plan_pieces
from mergekit_dpt.errors import NonFiniteError
from mergekit_dpt.io import save_file
from mergekit_dpt.provenance import provenance
from mergekit_dpt.taskvector import TaskVector
from mergekit_dpt.taskvector.source import VectorSource

SHAPES = {"a.0.w": (13, 5), "a.1.w": (29,), "b.0.w": (3,), "emb": (6, 7)}


def _vectors(seed: int, tasks: int = 3) -> list[dict[str, torch.Tensor]]:
    gen = torch.Generator().manual_seed(seed)  # quantised values: many exact ties across pieces
    return [{n: torch.round(torch.randn(s, generator=gen) * 3) / 3 for n, s in SHAPES.items()} for _ in range(tasks)]


def _analyze(monkeypatch: pytest.MonkeyPatch, chunk: int | None, *args: Any, **kwargs: Any) -> dict[str, Any]:
    monkeypatch.setattr(chunks_module, "CHUNK", chunk or 1 << 30)
    monkeypatch.setattr(chunks_module, "WHOLE", 8 if chunk else 1 << 30)
    out: dict[str, Any] = json.loads(json.dumps(analyze(*args, **kwargs).to_json()))
    return out


def _same(a: dict[str, Any], b: dict[str, Any]) -> None:
    cos_a, cos_b = a.pop("cosine"), b.pop("cosine")
    norms_a, norms_b = a.pop("norms"), b.pop("norms")
    assert a == b  # counts, thresholds, groups, pairs: bit for bit
    for row_a, row_b in zip(cos_a, cos_b):
        assert row_a == pytest.approx(row_b, abs=1e-6)  # float32 dots summed per piece
    assert norms_a == pytest.approx(norms_b, rel=1e-6)


@pytest.mark.parametrize("chunk", [1, 7])
@pytest.mark.parametrize(("method", "scope", "rule"), [("auto", "global", "exact_count"),
                                                       ("fused", "group", "exact_ge"),
                                                       ("three_pass", "global", "exact_count"),
                                                       ("three_pass", "group", "ties_reference"),
                                                       ("auto", "tensor", "strict_gt")])
def test_pieces_equal_whole_tensors(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, chunk: int, method: str,
                                    scope: str, rule: str) -> None:
    paths = []
    for i, v in enumerate(_vectors(chunk)):
        paths.append(tmp_path / f"t{i}.safetensors")
        save_file(v, paths[-1], provenance("task_vector", base={"name": "x"}))
    options = {"k": (1, 10, 25, 50, 100), "method": method, "scope": scope, "rule": rule,
               "count_zeros": method == "fused"}  # (zeros inactive and K reaching them: fused declines)
    _same(_analyze(monkeypatch, chunk, None, paths, **options), _analyze(monkeypatch, None, None, paths, **options))


def test_pieces_of_finetunes_and_in_memory_vectors(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    base, *tunes = _vectors(11, tasks=3)
    save_file(base, tmp_path / "base.safetensors")
    paths = []
    for i, tune in enumerate(tunes):
        paths.append(tmp_path / f"ft{i}.safetensors")
        save_file({k: base[k] + tune[k] for k in tune}, paths[-1])
    mixed = [str(paths[0]), TaskVector.from_dict(tunes[1]) * 0.5 + TaskVector.from_dict(tunes[0])]  # no ranges
    for inputs in (paths, mixed):
        chunked = _analyze(monkeypatch, 3, tmp_path / "base.safetensors", inputs, k=(5, 30))
        _same(chunked, _analyze(monkeypatch, None, tmp_path / "base.safetensors", inputs, k=(5, 30)))


def test_chunked_source_reads_ahead_and_in_any_order(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(chunks_module, "CHUNK", 10)
    monkeypatch.setattr(chunks_module, "WHOLE", 30)
    values = {"big": torch.arange(47.0), "small": torch.arange(20.0) - 5}
    vector = TaskVector.from_dict(values)
    source = VectorSource(vector, sorted(values))
    pieces = plan_pieces(sorted(values), source.numel)
    assert [(p.name, p.start, p.stop) for p in pieces] == [("big", 0, 10), ("big", 10, 20), ("big", 20, 30),
                                                            ("big", 30, 40), ("big", 40, 47), ("small", 0, 20)]
    chunked = ChunkedSource(source, pieces)
    try:
        order = [0, 1, 2, 5, 3, 0, 4, 5, 1]  # sequential reads are read ahead; others are read at once
        for i in order:
            p = pieces[i]
            assert torch.equal(chunked.values(p.label), values[p.name].reshape(-1)[p.start:p.stop])
    finally:
        chunked.close()


def test_a_non_finite_piece_names_the_tensor(monkeypatch: pytest.MonkeyPatch) -> None:
    bad = _vectors(3, tasks=2)
    bad[1]["a.0.w"][9, 2] = float("nan")
    bad[1]["a.0.w"][12, 0] = float("inf")
    monkeypatch.setattr(chunks_module, "CHUNK", 4)
    monkeypatch.setattr(chunks_module, "WHOLE", 4)
    with pytest.raises(NonFiniteError, match=r"'a.0.w' .* holds 1 NaN and 1 Inf"):
        analyze(None, [TaskVector.from_dict(v) for v in bad])


def test_pieces_of_adapters_and_adapted_models(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    pytest.importorskip("peft")
    from mergekit_dpt.taskvector.adapted import AdaptedModel
    from tests.adapters.loras import make_adapter, save_base

    base, other = save_base(tmp_path / "base"), save_base(tmp_path / "other", seed=4)
    config = {"r": 2, "lora_alpha": 4, "target_modules": ["q_proj", "down_proj", "embed_tokens"]}
    inputs = [make_adapter(base, tmp_path / "a1", seed=1, **config),
              AdaptedModel(str(other), str(make_adapter(other, tmp_path / "a2", seed=2, **config)))]
    chunked = _analyze(monkeypatch, 50, base, inputs, k=(1, 10, 50))
    _same(chunked, _analyze(monkeypatch, None, base, inputs, k=(1, 10, 50)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_signed_zeros_and_nans_count_as_in_the_three_pass_analysis(seed: int) -> None:
    """The counting pass compares sign bits when zeros are inactive and values finite: -0.0 and NaN,
    the only values where a sign bit and ``< 0`` disagree, must not change any count."""
    vectors = _vectors(seed, tasks=3)
    gen = torch.Generator().manual_seed(seed)
    for v in vectors:
        for t in v.values():
            flat = t.view(-1)
            flat[torch.rand(flat.shape, generator=gen) < 0.3] = -0.0
            flat[torch.rand(flat.shape, generator=gen) < 0.1] = 0.0
    tvs = [TaskVector.from_dict(v) for v in vectors]
    for zeros in (False, True):
        options = {"k": (1, 10, 25, 50, 90), "count_zeros": zeros}
        assert analyze(None, tvs, **options).to_json() == analyze(None, tvs, method="three_pass", **options).to_json()
    vectors[0]["a.0.w"][0, :3] = torch.tensor([float("nan"), -float("nan"), -float("inf")])
    tvs = [TaskVector.from_dict(v) for v in vectors]
    options = {"k": (1, 10, 50), "allow_nonfinite": True}  # (JSON text: NaN norms compare unequal as floats)
    fused = json.dumps(analyze(None, tvs, **options).to_json())
    assert fused == json.dumps(analyze(None, tvs, method="three_pass", **options).to_json())


@pytest.mark.parametrize("base", [False, True])
def test_scratch_memory_does_not_grow_with_the_largest_tensor(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                               base: bool) -> None:
    """Every reused buffer of the analysis (and of the selection it calls) holds at most one piece."""
    from mergekit_dpt.buffers import Buffers

    monkeypatch.setattr(chunks_module, "CHUNK", 1000)
    monkeypatch.setattr(chunks_module, "WHOLE", 1000)
    gen = torch.Generator().manual_seed(0)
    shapes = {"big.w": (50, 200), "small.w": (300,)}  # 10,000 entries: ten pieces
    paths = []
    for i in range(3):
        tensors = {n: torch.round(torch.randn(s, generator=gen) * 8) / 8 for n, s in shapes.items()}
        paths.append(tmp_path / f"{i}.safetensors")
        save_file(tensors, paths[-1], None if base else provenance("task_vector", base={"name": "x"}))
    largest = []
    get = Buffers.get

    def spy(self: Buffers, name: str, n: int, dtype: torch.dtype) -> torch.Tensor:
        largest.append(n)
        return get(self, name, n, dtype)

    monkeypatch.setattr(Buffers, "get", spy)
    for method in ("auto", "three_pass"):
        args = (paths[0], paths[1:]) if base else (None, paths[:2])
        analyze(*args, k=(1, 10, 50), method=method)
        assert largest and max(largest) <= 1000, method
        largest.clear()
