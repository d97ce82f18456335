"""The one-read analysis (sampled brackets, one counting pass) gives exactly the two- and three-pass results."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch

from mergekit_dpt.analysis import analyze
from mergekit_dpt.analysis import api as api_module
from mergekit_dpt.analysis import chunks as chunks_module
from mergekit_dpt.analysis import single as single_module
from mergekit_dpt.errors import NonFiniteError
from mergekit_dpt.io import save_file
from mergekit_dpt.provenance import provenance
from mergekit_dpt.select import keep_count

SIZES = {"layers.0.a": 3000, "layers.0.b": 1700, "layers.1.a": 2900, "layers.1.b": 2111, "layers.2.a": 4096}


@pytest.fixture
def small(monkeypatch: pytest.MonkeyPatch) -> list[bool]:
    """Constants scaled to ~14k coordinates; returns, per analysis, whether the one-read path answered."""
    monkeypatch.setattr(single_module, "MIN_COORDINATES", 1000)
    monkeypatch.setattr(single_module, "SAMPLE_RUN", 16)
    monkeypatch.setattr(single_module, "SAMPLE_EVERY", 4)
    monkeypatch.setattr(single_module, "VARIANCE_EVERY", 2)
    used: list[bool] = []
    real = single_module.single_counts

    def spy(*args: Any, **kwargs: Any) -> Any:
        out = real(*args, **kwargs)
        used.append(out is not None)
        return out

    monkeypatch.setattr(api_module, "single_counts", spy)
    return used


def _vectors(seed: int, quantise: bool, dtype: torch.dtype = torch.float32) -> list[dict[str, torch.Tensor]]:
    gen = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(2):
        v = {n: torch.randn(s, generator=gen) * (1 + i % 3) for i, (n, s) in enumerate(SIZES.items())}
        if quantise:  # few distinct magnitudes: many exact ties at every threshold, across tensors
            v = {n: torch.round(t * 4) / 4 for n, t in v.items()}
        out.append({n: t.to(dtype) for n, t in v.items()})
    return out


def _files(tmp_path: Path, vectors: list[dict[str, torch.Tensor]]) -> list[Path]:
    paths = []
    for i, v in enumerate(vectors):
        paths.append(tmp_path / f"tau{i}.safetensors")
        save_file(v, paths[-1], provenance("task_vector", base={"name": "x"}))
    return paths


def _json(*args: Any, **kwargs: Any) -> str:
    return json.dumps(analyze(*args, **kwargs).to_json())


def _reference(vectors: list[dict[str, torch.Tensor]], percents: tuple[float, ...]) -> list[dict[str, Any]]:
    """Global exact-count masks from a full stable sort (ties: earlier position first, zeros inactive)."""
    flat = [torch.cat([v[n].float().reshape(-1) for n in sorted(v)]) for v in vectors]
    out = []
    for percent in percents:
        masks, thresholds = [], []
        for x in flat:
            k = keep_count(x.numel(), percent)
            order = torch.sort(-x.abs(), stable=True).indices[:k]
            mask = torch.zeros(x.numel(), dtype=torch.bool)
            mask[order] = True
            masks.append(mask & (x != 0))
            thresholds.append(float(x.abs()[order[-1]]))
        both = masks[0] & masks[1]
        out.append({"active": [int(m.sum()) for m in masks], "conflict": int(both.sum()),
                    "same_sign": int((both & ((flat[0] < 0) == (flat[1] < 0))).sum()), "thresholds": thresholds})
    return out


@pytest.mark.parametrize("quantise", [False, True])
def test_one_read_equals_sorted_reference(tmp_path: Path, small: list[bool], quantise: bool) -> None:
    vectors = _vectors(1, quantise)
    percents = (1.0, 10.0, 25.0, 50.0)
    report = json.loads(_json(None, _files(tmp_path, vectors), k=percents, names=["a", "b"]))
    assert small == [True]
    for got, want in zip(report["results"], _reference(vectors, percents)):
        assert [got["active"]["a"], got["active"]["b"]] == want["active"]
        assert got["conflict"] == want["conflict"]
        assert got["pairs"][0]["same_sign"] == want["same_sign"]
        assert [got["thresholds"]["a"], got["thresholds"]["b"]] == want["thresholds"]


@pytest.mark.parametrize(("scope", "rule", "percents"), [
    ("global", "exact_count", (1, 10, 25, 50)),
    ("global", "exact_ge", (0.5, 3, 10, 25, 50, 75)),  # 6 K: 16-bit codes
    ("global", "strict_gt", (5, 50)),
    ("global", "ties_reference", (1, 10, 25, 50)),
    ("group", "exact_count", (1, 10, 25, 50)),
    ("group", "ties_reference", (20,)),
])
@pytest.mark.parametrize("quantise", [False, True])
def test_one_read_equals_two_and_three_passes(tmp_path: Path, small: list[bool], scope: str, rule: str,
                                              percents: tuple[float, ...], quantise: bool) -> None:
    paths = _files(tmp_path, _vectors(2, quantise))
    options: dict[str, Any] = {"k": percents, "scope": scope, "rule": rule}
    if scope == "group":
        options["groups"] = ["first=^layers\\.[01]\\.", "rest=^layers\\.2\\."]
    one = _json(None, paths, **options)
    assert small == [True]
    assert one == _json(None, paths, method="fused", **options)
    assert one == _json(None, paths, method="three_pass", **options)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_inputs(tmp_path: Path, small: list[bool], dtype: torch.dtype) -> None:
    paths = _files(tmp_path, _vectors(3, False, dtype))  # half-precision values tie often
    one = _json(None, paths, k=(1, 10, 25, 50))
    assert small == [True]
    assert one == _json(None, paths, k=(1, 10, 25, 50), method="three_pass")


def test_tensors_above_the_piece_size(tmp_path: Path, small: list[bool], monkeypatch: pytest.MonkeyPatch) -> None:
    paths = _files(tmp_path, _vectors(4, True))
    whole = _json(None, paths, k=(1, 10, 25, 50), method="three_pass")
    monkeypatch.setattr(chunks_module, "CHUNK", 1000)
    monkeypatch.setattr(chunks_module, "WHOLE", 1000)
    assert _json(None, paths, k=(1, 10, 25, 50)) == whole  # pieces of 1000 entries, counts unchanged
    assert small == [True]


def test_a_misleading_sample_falls_back(tmp_path: Path, small: list[bool], monkeypatch: pytest.MonkeyPatch) -> None:
    """Where the sampled runs are unlike the rest of the data the bracket misses; the answer stays exact."""
    monkeypatch.setattr(single_module, "Z_SCORE", 0.0)
    vectors = _vectors(5, False)
    for v in vectors:
        for t in v.values():
            n = t.numel()
            runs = max(1, n // (16 * 4))
            for start in ((j * n) // runs for j in range(runs)):
                t[start : start + 16] *= 1e-3  # every sampled run is tiny: the sample puts thresholds too low
    paths = _files(tmp_path, vectors)
    one = _json(None, paths, k=(10, 50))
    assert small == [False]
    assert one == _json(None, paths, k=(10, 50), method="three_pass")


def test_cases_it_leaves_to_the_two_pass_path(tmp_path: Path, small: list[bool]) -> None:
    paths = _files(tmp_path, _vectors(6, True))
    for options in ({"count_zeros": True}, {"allow_nonfinite": True}, {"k": (100,)}):
        assert _json(None, paths, **options) == _json(None, paths, method="three_pass", **options)
    assert small == [False, False, False]


@pytest.mark.parametrize("at", [1000, 0])  # inside no sampled run (runs of 16 every 64 entries) / the first
def test_a_nan_anywhere_is_an_error(tmp_path: Path, small: list[bool], at: int) -> None:
    """The sample reads the start of every tensor unchecked; the pass checks every value it counts."""
    vectors = _vectors(6, False)
    vectors[1]["layers.1.a"][at] = float("nan")
    vectors[1]["layers.1.a"][at + 1] = -float("inf")
    paths = _files(tmp_path, vectors)
    with pytest.raises(NonFiniteError, match=r"'layers.1.a' .* holds 1 NaN and 1 Inf"):
        analyze(None, paths, k=(10, 50))


@pytest.mark.parametrize(("num_k", "one_read"), [(12, True), (70, False)])  # 16-bit cells / beyond 16-bit codes
def test_many_k(tmp_path: Path, small: list[bool], num_k: int, one_read: bool) -> None:
    paths = _files(tmp_path, _vectors(7, True))
    percents = tuple(round(1 + i * 90 / num_k, 3) for i in range(num_k))
    one = _json(None, paths, k=percents)
    assert small == [one_read]
    assert one == _json(None, paths, k=percents, method="three_pass")
