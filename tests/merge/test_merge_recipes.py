"""Recipes: our TOML format, and mergekit YAML run with mergekit's semantics."""

from __future__ import annotations

import builtins
from pathlib import Path
from typing import Any

import pytest
import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.merge import merge
from mergekit_dpt.merge.recipes import load_recipe, parse_mergekit_yaml
from tests.merge.mergehelpers import checkpoint_set, perturb, random_model, write


def _mergekit_ties(base: dict, fts: list[dict], weights: list[float], densities: list[float],
                   normalize: bool, lam: float) -> dict[str, torch.Tensor]:
    """mergekit's generalized task arithmetic for ``ties``, written from its documented algorithm."""
    out = {}
    for key, b in base.items():
        deltas = []
        for ft, w, density in zip(fts, weights, densities):
            delta = (ft[key] - b).reshape(-1)
            if density < 1:
                k = max(1, int(density * delta.numel()))
                order = torch.argsort(delta.abs(), descending=True, stable=True)[:k]
                kept = torch.zeros_like(delta)
                kept[order] = delta[order]
                delta = kept
            deltas.append(delta * w)
        stacked = torch.stack(deltas)
        majority = torch.where(stacked.sum(0) >= 0, 1.0, -1.0)
        agree = stacked.sign() == majority
        mixed = (stacked * agree).sum(0)
        divisor = (torch.tensor(weights)[:, None] * agree).sum(0)
        divisor[divisor == 0] = 1
        if normalize:
            mixed = mixed / divisor
        out[key] = b + lam * mixed.reshape(b.shape)
    return out


def _yaml(base: Path, plan: Path, pred: Path, extra: str = "", normalize: str = "true") -> str:
    return (f"merge_method: ties\nbase_model: {base}\nmodels:\n  - model: {base}\n"
            f"  - model: {plan}\n    parameters:\n      weight: 1.0\n      density: 0.3\n"
            f"  - model: {pred}\n    parameters:\n      weight: 0.7\n      density: 0.5\n"
            f"parameters:\n  normalize: {normalize}\n  int8_mask: true\n  lambda: 0.9\ndtype: float32\n{extra}")


@pytest.mark.parametrize("normalize", [True, False])
def test_mergekit_ties_yaml_gives_mergekit_tensors(tmp_path: Path, normalize: bool) -> None:
    model = random_model(0, width=24)
    plan, pred = perturb(model, 1), perturb(model, 2)
    paths = [write(tmp_path / f"{n}.safetensors", m) for n, m in (("base", model), ("plan", plan), ("pred", pred))]
    (tmp_path / "ties.yml").write_text(_yaml(*paths, normalize=str(normalize).lower()))
    recipe = load_recipe(tmp_path / "ties.yml")
    assert recipe.method == "ties" and recipe.weights == [1.0, 0.7] and recipe.params["k"] == [30.0, 50.0]
    ours = merge(recipe.method, recipe.base, recipe.inputs, weights=recipe.weights, **recipe.params).to_dict()
    reference = _mergekit_ties(model, [plan, pred], [1.0, 0.7], [0.3, 0.5], normalize, 0.9)
    assert all(torch.allclose(ours[k], reference[k], atol=1e-6, rtol=0) for k in model)


def test_mergekit_dare_and_linear_translations() -> None:
    dare = parse_mergekit_yaml("merge_method: dare_ties\nbase_model: b\nmodels:\n  - model: a\n    parameters:\n"
                               "      weight: 0.5\n      density: 0.3\n")
    assert dare.method == "dare_ties" and dare.weights == [0.5]
    assert dare.params == {"lambda": 1.0, "p": [0.7], "rescale": "l1", "trim": False, "scope": "tensor",
                           "zero_sign": "positive", "disjoint": "sum"}
    linear = parse_mergekit_yaml("merge_method: linear\nmodels:\n  - model: a\n    parameters: {weight: 1}\n"
                                 "  - model: b\n    parameters: {weight: 3}\ndtype: bfloat16\n")
    assert linear.base is None and linear.inputs == ["a", "b"] and linear.options == {"dtype": "bfloat16"}
    ta = parse_mergekit_yaml("merge_method: dare_linear\nbase_model: b\nparameters: {weight: 1, density: 0.5}\n"
                             "models:\n  - model: a\n  - model: c\n")
    assert ta.method == "dare_task_arithmetic" and ta.params["p"] == [0.5, 0.5] and ta.weights == [1.0, 1.0]


@pytest.mark.parametrize(("text", "message"), [
    ("merge_method: ties\nbase_model: b\nmodels:\n  - model: a\n    parameters: {weight: 1, desnity: 0.2}\n",
     "desnity"),
    ("merge_method: karcher\nbase_model: b\nmodels:\n  - model: a\n", "not supported"),
    ("merge_method: slerp\nbase_model: b\nmodels:\n  - model: a\n  - model: b\n", "needs parameter t"),
    ("merge_method: slerp\nbase_model: b\nmodels:\n  - model: a\n    parameters: {t: 0.5}\n", "whole merge"),
    ("merge_method: ties\nbase_model: b\nmodels:\n  - model: a\n    parameters:\n      weight:\n"
     "        - pattern: mlp\n          value: 1\n", "pattern"),
    ("merge_method: ties\nbase_model: b\nmodules: {}\nmodels:\n  - model: a\n", "modules"),
    ("merge_method: slerp\nbase_model: b\nparameters: {t: 0.5}\nchat_template: chatml\nmodels:\n  - model: a\n",
     "chat_template"),
    ("merge_method: ties\nbase_model: b\ntokenizer_source: union\nmodels:\n  - model: a\n", "tokenizer_source"),
    ("merge_method: ties\nbase_model: b\nmodels:\n  - model: a\n    parameters: {weight: {valeu: 1}}\n",
     "valeu"),
    ("merge_method: ties\nbase_model: b\nmodels:\n  - model: a\n", "no weight"),
    ("merge_method: ties\nmodels:\n  - model: a\n    parameters: {weight: 1}\n", "needs base_model"),
    ("merge_method: ties\nbase_model: b\nmodels:\n  - model: a\n    parameters: {weight: 1}\ndtype: int8\n", "dtype"),
])
def test_unsupported_mergekit_keys_are_errors(text: str, message: str) -> None:
    with pytest.raises(ParameterError, match=message):
        parse_mergekit_yaml(text)


def test_yaml_without_pyyaml_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    real = builtins.__import__

    def no_yaml(name: str, *args: Any, **kwargs: Any) -> Any:
        if name == "yaml":
            raise ImportError("no yaml")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_yaml)
    with pytest.raises(ParameterError, match=r"mergekit-dpt\[yaml\]"):
        parse_mergekit_yaml("merge_method: ties")


def test_toml_recipe(tmp_path: Path) -> None:
    base, plan, pred = checkpoint_set(tmp_path)
    (tmp_path / "recipe.toml").write_text(
        'method = "sparse"\nbase = "base.safetensors"\noutput = "out.safetensors"\ndtype = "bfloat16"\nseed = 3\n'
        '[parameters]\nk = 5\noverlap = "mean"\n'
        '[[inputs]]\npath = "plan.safetensors"\nname = "plan"\nweight = 0.5\n'
        '[[inputs]]\npath = "pred.safetensors"\nname = "pred"\n')
    recipe = load_recipe(tmp_path / "recipe.toml")
    assert recipe.base == str(base) and recipe.inputs == [str(plan), str(pred)] and recipe.names == ["plan", "pred"]
    assert recipe.params == {"k": 5, "overlap": "mean"} and recipe.weights == [0.5, 1.0]
    assert recipe.options == {"output": str(tmp_path / "out.safetensors"), "dtype": "bfloat16", "seed": 3}
    (tmp_path / "bad.toml").write_text('method = "ties"\nbase = "b"\nouput = "x"\n[[inputs]]\npath = "a"\n')
    with pytest.raises(ParameterError, match="ouput"):
        load_recipe(tmp_path / "bad.toml")
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ParameterError, match=r"\.toml"):
        load_recipe(tmp_path / "bad.json")
