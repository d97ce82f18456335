"""``merge --device cuda`` and ``analyze --device cuda`` against the CPU (skipped without CUDA).

What must match bit for bit and what within 1e-6 (README, "Merging on a GPU"): with the default
weights (all 1) every method whose arithmetic is selection, masks and element-wise operations
summed in a fixed task order gives the CPU's bytes; the methods in ``REDUCING`` take norms, dot
products or angles (reductions whose order differs on a GPU) and agree within 1e-6. Weights other
than 1 may be fused into one multiply-add on the GPU (one rounding instead of two): within 1e-6.
benchmarks/gpu_check.sh runs this module.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from mergekit_dpt.analysis import analyze
from mergekit_dpt.merge import merge, method_names
from mergekit_dpt.merge.registry import get_method
from tests.helpers import perturb, random_model, write

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")

REDUCING = {"tswitch", "model_stock", "multislerp", "nuslerp", "slerp"}
PARAMS: dict[str, dict] = {"ties": {"k": 20}, "sparse": {"k": 10}, "dare_ties": {"p": 0.5, "k": 30},
                           "dare_linear": {"p": 0.3}, "dare_task_arithmetic": {"p": 0.3},
                           "localize_stitch": {"k": 5}, "breadcrumbs": {"k": 30}}
SHAPES = {"embed.weight": (300, 64), "layers.0.weight": (640, 640), "layers.0.norm": (64,),
          "head.weight": (1000, 700)}  # the last one spans several engine chunks


def _inputs(method: str) -> tuple[dict[str, torch.Tensor], list[dict[str, torch.Tensor]]]:
    model = random_model(0, SHAPES)
    count = 1 if method == "slerp" else 2
    return model, [perturb(model, s, scale=0.02) for s in range(1, count + 1)]


@pytest.mark.parametrize("method", method_names())
@pytest.mark.parametrize("scope", ["global", "tensor"])
def test_merge_on_cuda_equals_the_cpu(method: str, scope: str) -> None:
    base, fts = _inputs(method)
    params = {"seed": 1, **PARAMS.get(method, {})}
    if "scope" in {f.name for f in dataclasses.fields(get_method(method).params)}:
        params["scope"] = scope
    elif scope == "tensor":
        pytest.skip("no scope parameter: one run is enough")
    cpu = merge(method, base, fts, **params).to_dict()
    gpu = merge(method, base, fts, device="cuda", **params).to_dict()
    assert cpu.keys() == gpu.keys()
    for key in cpu:
        assert gpu[key].device.type == "cpu"  # brought back
        if method in REDUCING:
            torch.testing.assert_close(gpu[key], cpu[key], rtol=1e-6, atol=1e-6)
        else:
            assert torch.equal(gpu[key], cpu[key]), (method, key)


@pytest.mark.parametrize("method", sorted(set(method_names()) - {"slerp"}))
def test_merge_on_cuda_with_weights_is_within_1e6(method: str) -> None:
    base, fts = _inputs(method)
    params = {"seed": 1, "weights": [1.0, 0.7], **PARAMS.get(method, {})}
    cpu = merge(method, base, fts, **params).to_dict()
    gpu = merge(method, base, fts, device="cuda", **params).to_dict()
    for key in cpu:
        torch.testing.assert_close(gpu[key], cpu[key], rtol=1e-6, atol=1e-6)
        if method in PARAMS and "k" in PARAMS[method]:  # the selection itself is exact
            assert torch.equal(gpu[key] == base[key], cpu[key] == base[key]), (method, key)


@pytest.mark.parametrize(("num_tasks", "method", "scope"), [(2, "fused", "global"), (3, "fused", "group"),
                                                            (2, "three_pass", "global"), (2, "auto", "tensor")])
def test_analyze_on_cuda_gives_the_cpu_report(tmp_path: Path, num_tasks: int, method: str, scope: str) -> None:
    base = random_model(0, SHAPES)
    files = [write(tmp_path / f"ft{s}.safetensors", perturb(base, s)) for s in range(1, num_tasks + 1)]
    base_file = write(tmp_path / "base.safetensors", base)
    kwargs = {"base": base_file, "method": method, "scope": scope, "k": (1, 10, 50)}
    cpu = analyze(inputs=files, **kwargs).to_json()
    gpu = analyze(inputs=files, device="cuda", **kwargs).to_json()
    for field in ("cosine", "norms"):  # sums of products: reduction order differs on the GPU
        a, b = cpu.pop(field), gpu.pop(field)
        flat_a = torch.tensor([x for row in a for x in row] if field == "cosine" else list(a.values()),
                              dtype=torch.float64)
        flat_b = torch.tensor([x for row in b for x in row] if field == "cosine" else list(b.values()),
                              dtype=torch.float64)
        torch.testing.assert_close(flat_b, flat_a, rtol=1e-6, atol=1e-6)
    assert gpu == cpu  # counts, overlaps, thresholds: exact
