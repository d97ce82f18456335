"""The registry, plugins through entry points, and the typed parameter schemas."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import pytest
import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge import MethodSpec, Registry, get_method, merge, param, registry
from mergekit_dpt.merge.methods import builtin_methods
from mergekit_dpt.merge.params import describe, params_to_json, parse_params
from tests.merge.mergehelpers import merged_w

PLUGIN = '''
from dataclasses import dataclass
from mergekit_dpt.merge import MethodSpec, param

@dataclass(frozen=True)
class MaxParams:
    scale: float = param(1.0, "multiplies the result", low=0)

def combine(base, deltas, weights, p, stats):
    return torch.stack(deltas).abs().amax(0) * p.scale

import torch
SPEC = MethodSpec(name="toy_max", summary="largest |tau|", reference="a test", params=MaxParams, combine=combine)
'''


@dataclass(frozen=True)
class _Params:
    scale: float = param(1.0, "a scale")


def _spec(name: str) -> MethodSpec:
    return MethodSpec(name, "s", "r", _Params, lambda base, deltas, weights, p, stats: deltas[0])


def test_one_registry_refuses_duplicates() -> None:
    reg = Registry([_spec("a")])
    with pytest.raises(ParameterError, match="already registered"):
        reg.register(_spec("a"))
    with pytest.raises(ParameterError, match="lower-case"):
        reg.register(_spec("Bad Name"))
    with pytest.raises(ParameterError, match="known methods: a"):
        reg.get("b")
    names = [s.name for s in builtin_methods()]
    assert len(names) == len(set(names)) >= 12


def _plugin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str = "toy_max") -> metadata.EntryPoint:
    (tmp_path / "toy_plugin.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop("toy_plugin", None)
    return metadata.EntryPoint(name=name, value="toy_plugin:SPEC", group=registry.ENTRY_POINT_GROUP)


def test_a_plugin_merges_through_the_entry_point(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ep = _plugin(tmp_path, monkeypatch)
    monkeypatch.setattr(registry, "plugin_entry_points", lambda: [ep])
    registry.default_registry.cache_clear()
    try:
        assert "toy_max" in registry.method_names()
        out = merge("toy_max", {"w": torch.zeros(3)}, [{"w": torch.tensor([1.0, -2.0, 0.5])},
                                                    {"w": torch.tensor([-3.0, 1.0, 0.25])}], scale=2)
        assert out["w"].tolist() == [6.0, 4.0, 1.0]
    finally:
        registry.default_registry.cache_clear()


def test_plugin_problems_are_reported(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ep = _plugin(tmp_path, monkeypatch, name="other_name")
    with pytest.raises(ParameterError, match="names must agree"):
        Registry([], [ep]).get("other_name")
    broken = metadata.EntryPoint(name="broken", value="no_such_module:SPEC", group=registry.ENTRY_POINT_GROUP)
    with pytest.raises(ParameterError, match="failed to load"):
        Registry([], [broken]).get("broken")
    clash = metadata.EntryPoint(name="ties", value="toy_plugin:SPEC", group=registry.ENTRY_POINT_GROUP)
    with pytest.raises(ParameterError, match="already registered"):
        Registry(builtin_methods(), [clash])


def test_get_method_passes_specs_through() -> None:
    spec = _spec("inline")
    assert get_method(spec) is spec
    assert merged_w(spec, [[1.0, 2.0]], [0.0, 0.0]) == [1.0, 2.0]  # type: ignore[arg-type]


def test_schema_parsing() -> None:
    ties = get_method("ties").params
    p = parse_params(ties, {"k": "20,10", "lambda": "0.5", "scope": "tensor", "min_keep": "1"}, 2)
    assert p.k == (20.0, 10.0) and p.lam == 0.5 and p.scope == "tensor" and p.min_keep == 1
    assert parse_params(ties, {"lam": 2}, 1).lam == 2.0
    assert params_to_json(p)["lambda"] == 0.5
    for raw, message in [({"k": "20,10,5"}, "one per task"), ({"k": 101}, r"outside \(0, 100\]"),
                         ({"scope": "layer"}, "one of global, tensor"), ({"lambda": "x"}, "a number"),
                         ({"min_keep": 1.5}, "integer"), ({"kk": 1}, "parameters are: k, scope"),
                         ({"lam": 1, "lambda": 2}, "twice")]:
        with pytest.raises(ParameterError, match=message):
            parse_params(ties, raw, 2, "ties")
    dare = get_method("dare_ties").params
    assert parse_params(dare, {"trim": "false"}, 1).trim is False
    with pytest.raises(ParameterError, match="true or false"):
        parse_params(dare, {"trim": "maybe"}, 1)
    with pytest.raises(ParameterError, match="density - epsilon"):
        parse_params(get_method("della").params, {"density": 0.1, "epsilon": 0.2}, 1)


def test_every_builtin_describes_its_parameters() -> None:
    for spec in builtin_methods():
        rows = describe(spec.params)
        assert spec.summary and spec.reference
        assert all(row["help"] for row in rows)
        parse_params(spec.params, {}, 2, spec.name)  # defaults are valid


def test_a_whole_tensor_method_gets_shaped_tensors_and_the_top_k_masks(monkeypatch: pytest.MonkeyPatch) -> None:
    from mergekit_dpt.merge import Request, TopK, selection, steps
    from mergekit_dpt.select import TieRule

    seen: list[tuple[int, ...]] = []

    def masked(base, deltas, weights, p, stats):  # type: ignore[no-untyped-def]
        seen.extend([tuple(base.shape), *(tuple(d.shape) for d in deltas), *(tuple(m.shape) for m in stats.masks)])
        return steps.masked_sum(deltas, stats.masks, weights) * p.scale

    spec = MethodSpec("masked_plugin", "s", "r", _Params, masked,
                      stats=lambda p, n: Request(TopK((10.0,) * n, TieRule.EXACT_GE, label="localized"), masks=True))
    base = {"w": torch.zeros(30, 20), "b": torch.zeros(7)}
    gen = torch.Generator().manual_seed(0)
    tuned = [{k: torch.randn(v.shape, generator=gen) for k, v in base.items()} for _ in range(2)]
    monkeypatch.setattr(selection, "CHUNK", 64)  # several chunks: the masks are put together by the engine
    ours = merge(spec, base, tuned).to_dict()
    sparse = merge("sparse", base, tuned, k=10).to_dict()
    assert all(torch.equal(ours[k], sparse[k]) for k in base)
    assert set(seen) == {(30, 20), (7,)}
