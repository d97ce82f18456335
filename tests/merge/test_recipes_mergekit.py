"""mergekit configs: gradients, filters, slices, passthrough, explain (tiny transformers models)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.io import open_checkpoint
from mergekit_dpt.merge.recipes import explain, load_recipe, parse_mergekit_yaml, write_recipe
from mergekit_dpt.merge.recipes.settings import depth, evaluate
from tests.merge.mergehelpers import read_state, slerp64

EXAMPLES = Path(__file__).parent / "mergekit_examples"


def test_gradient_interpolates_with_truncation_and_endpoints() -> None:
    grad = [0, 0.5, 0.3, 0.7, 1]
    assert evaluate(grad, "x", 0.0) == 0 and evaluate(grad, "x", 1.0) == 1
    assert evaluate(grad, "x", 0.3) == pytest.approx(0.8 * 0.5 + 0.2 * 0.3)  # x = 1.2: between a[1] and a[2]
    assert evaluate(grad, "x", 0.75) == pytest.approx(0.7)  # x = 3.0 exactly
    assert evaluate(["a", "b", "c"], "x", 0.6) == "b"  # non-numeric lists pick a[int(t (n - 1))]
    assert [depth(i, 5) for i in range(5)] == [0, 0.25, 0.5, 0.75, 1] and depth(0, 1) == 1


def test_filters_match_substrings_in_order_with_a_final_default() -> None:
    setting = [{"filter": "self_attn", "value": [0, 1]}, {"filter": "mlp", "value": 2}, {"value": 3}]
    assert evaluate(setting, "model.layers.0.self_attn.q_proj.weight", 0.5) == 0.5
    assert evaluate(setting, "model.layers.0.mlp.up_proj.weight", 0.5) == 2
    assert evaluate(setting, "model.norm.weight", 0.5) == 3
    assert evaluate([{"filter": "mlp", "value": 1}], "model.norm.weight", 0.0) is None
    assert evaluate({"filter": "mlp", "value": [0, 2]}, "layers.1.mlp.w", 0.25) == 0.5  # one entry, unlisted
    assert evaluate([True, False], "x", 0.6) is True  # booleans pick, they do not interpolate


def test_lookup_order_is_model_then_slice_then_top_level() -> None:
    text = ("merge_method: ties\nbase_model: b\nparameters: {weight: 0.1, density: 0.9}\nslices:\n"
            "  - sources:\n      - model: b\n        layer_range: [0, 2]\n"
            "      - model: a\n        layer_range: [0, 2]\n"
            "        parameters:\n          weight: [{filter: mlp, value: 5}]\n    parameters: {density: 0.4}\n")
    config = parse_mergekit_yaml(text).config
    s = config.slices[0]
    assert config.value("weight", "a", "layers.0.mlp.w", 0.0, s) == 5
    assert config.value("weight", "a", "layers.0.attn.w", 0.0, s) == 0.1  # no filter matched: top level
    assert config.value("density", "a", "x", 0.0, s) == 0.4
    assert config.value("lambda", None, "x", 0.0, s) == 1.0  # mergekit's default


def test_unsupported_key_names_the_key_and_the_file(tmp_path: Path) -> None:
    path = tmp_path / "bad.yml"
    path.write_text("merge_method: slerp\nbase_model: a\nparameters: {t: 0.5}\nmodels:\n  - model: a\n"
                    "  - model: b\ntokenizer: {source: union}\n")
    with pytest.raises(ParameterError, match=r"bad\.yml.*tokenizer"):
        load_recipe(path)


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("transformers")
    from tests.merge.mergekit_examples.models import build_models

    folder = tmp_path_factory.mktemp("mk")
    build_models(folder, ("llama2", "orca", "platypus", "wizardmath"))
    return folder


def _run(models: Path, fixture: str, monkeypatch: pytest.MonkeyPatch) -> tuple[dict[str, torch.Tensor], Path]:
    monkeypatch.chdir(models)
    shutil.copy(EXAMPLES / fixture, models / fixture)
    out = models / ("out-" + fixture.removesuffix(".yml"))
    write_recipe(load_recipe(fixture), out, overwrite=True)
    with open_checkpoint(out) as ckpt:
        return {k: ckpt.get_tensor(k) for k in ckpt.keys()}, out




def _gradient_t(name: str) -> float:
    """examples/gradient-slerp.yml by hand: self_attn and mlp gradients over 6 layers, 0.5 elsewhere."""
    parts = name.split(".")
    if "layers" not in parts:
        return 0.5
    x = int(parts[parts.index("layers") + 1]) / 5 * 4  # t (n - 1) over the 5 anchors
    i, f = int(x), x - int(x)
    for key, anchors in (("self_attn", [0, 0.5, 0.3, 0.7, 1]), ("mlp", [1, 0.5, 0.7, 0.3, 0])):
        if key in name:
            return (1 - f) * anchors[i] + f * anchors[min(i + 1, 4)]
    return 0.5


def test_gradient_slerp_example_matches_the_closed_form(models: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out, _ = _run(models, "gradient-slerp.yml", monkeypatch)
    orca, platypus = read_state(models / "orca"), read_state(models / "platypus")
    assert set(out) == set(orca)
    for key in orca:
        expected = slerp64(_gradient_t(key), orca[key], platypus[key]).float()
        assert torch.allclose(out[key], expected, atol=1e-6, rtol=0), key


def test_passthrough_stacks_layer_ranges(models: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out, folder = _run(models, "orcamini-platy-44layer.yml", monkeypatch)
    orca, platypus = read_state(models / "orca"), read_state(models / "platypus")
    assert json.loads((folder / "config.json").read_text())["num_hidden_layers"] == 8
    assert torch.equal(out["model.embed_tokens.weight"], orca["model.embed_tokens.weight"])
    for key in ("model.norm.weight", "lm_head.weight"):  # after the layers: the last slice's model
        assert torch.equal(out[key], platypus[key])
    for layer, (source, src_layer) in enumerate([(orca, i) for i in range(4)] + [(platypus, i) for i in range(2, 6)]):
        name = f"model.layers.{layer}.self_attn.q_proj.weight"
        assert torch.equal(out[name], source[f"model.layers.{src_layer}.self_attn.q_proj.weight"]), name
    assert not any(k.startswith("model.layers.8.") for k in out)


def test_explain_evaluates_without_reading_tensors(models: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(models)
    shutil.copy(EXAMPLES / "gradient-slerp.yml", models / "gradient-slerp.yml")
    from mergekit_dpt.merge.recipes import layout

    def no_data(*args: object, **kwargs: object) -> None:
        raise AssertionError("explain read tensor data")

    monkeypatch.setattr(layout.RenamedStore, "get_tensor", no_data)
    text = explain("gradient-slerp.yml")
    assert "layer 1 <- orca layer 1, platypus layer 1: self_attn.k_proj.weight" in text
    lines = text.splitlines()
    attn = lines.index(next(x for x in lines if x.startswith("  layer 1 ") and "self_attn" in x))
    assert lines[attn + 1].strip() == "t=0.4"  # x = 0.8: 0.2 * 0 + 0.8 * 0.5
    assert "model.norm.weight <- orca, platypus" in text


def _ties_reference(base: torch.Tensor, fts: list[torch.Tensor], weights: list[float],
                    densities: list[float]) -> torch.Tensor:
    """mergekit's ties on one tensor, from its documented algorithm (int(d n) kept, sign by weighted sum)."""
    deltas = []
    for ft, w, d in zip(fts, weights, densities):
        delta = (ft - base).reshape(-1)
        if d < 1:
            keep = torch.argsort(delta.abs(), descending=True, stable=True)[:int(d * delta.numel())]
            kept = torch.zeros_like(delta)
            kept[keep] = delta[keep]
            delta = kept
        deltas.append(delta * w)
    stacked = torch.stack(deltas)
    agree = stacked.sign() == torch.where(stacked.sum(0) >= 0, 1.0, -1.0)
    divisor = (torch.tensor(weights)[:, None] * agree).sum(0)
    divisor[divisor == 0] = 1
    return base + ((stacked * agree).sum(0) / divisor).reshape(base.shape)


def test_ties_example_with_gradients_and_a_filtered_weight(models: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out, _ = _run(models, "ties.yml", monkeypatch)
    base = read_state(models / "llama2")
    fts = [read_state(models / m) for m in ("orca", "platypus", "wizardmath")]
    for key in base:
        parts = key.split(".")
        t = int(parts[parts.index("layers") + 1]) / 5 if "layers" in parts else 0.0
        density0 = (1 - (t * 2 - int(t * 2))) * [1, 0.7, 0.1][int(t * 2)] + (t * 2 - int(t * 2)) * [1, 0.7, 0.1][
            min(int(t * 2) + 1, 2)]
        x = t * 3
        weight1 = (1 - (x - int(x))) * [0, 0.3, 0.7, 1][int(x)] + (x - int(x)) * [0, 0.3, 0.7, 1][min(int(x) + 1, 3)]
        weights = [1.0, weight1, 0.5 if "mlp" in key else 0.0]
        expected = _ties_reference(base[key], [f[key] for f in fts], weights, [density0, 0.5, 0.33])
        assert torch.allclose(out[key], expected, atol=1e-6, rtol=0), key


@pytest.mark.parametrize("params", ["  t: [0, 1]\n", "  t: 0.5\n"])  # per-tensor values, and the plain path
def test_tokenizer_source_and_chat_template(models: Path, monkeypatch: pytest.MonkeyPatch, params: str) -> None:
    monkeypatch.chdir(models)
    for name, vocab in (("orca", "orca-vocab"), ("platypus", "platypus-vocab")):
        (models / name / "tokenizer_config.json").write_text(json.dumps({"vocab": vocab}))
    template = "{% for m in messages %}{{ m['content'] }}{% endfor %}"
    (models / "tok.yml").write_text(f"merge_method: slerp\nbase_model: orca\nmodels:\n  - model: orca\n"
                                    f"  - model: platypus\nparameters:\n{params}tokenizer_source: platypus\n"
                                    f"chat_template: \"{template}\"\n")
    out = models / "out-tok"
    write_recipe(load_recipe("tok.yml"), out, overwrite=True)
    written = json.loads((out / "tokenizer_config.json").read_text())
    assert written == {"vocab": "platypus-vocab", "chat_template": template}
    assert json.loads((out / "config.json").read_text())["num_hidden_layers"] == 6


def _crumbs(values: list[float], **params: object) -> list[float]:
    from mergekit_dpt.merge import merge

    base = {"w": torch.zeros(len(values))}
    out = merge("breadcrumbs", base, [{"w": torch.tensor(values)}], scope="tensor", outliers="mergekit",
                lam=1.0, **params)["w"]
    return [round(float(v), 6) for v in out]


def test_breadcrumbs_with_mergekit_counts() -> None:
    values = [0.1, -0.9, 0.5, 0.3, -0.2, 0.8, 0.05, -0.4, 0.6, 0.7]  # |.| ranks: 0.9 0.8 0.7 0.6 0.5 0.4 ...
    # keep int(0.4 * 10) = 4 after removing int(0.1 * 10) = 1 outlier: 0.8, 0.7, 0.6, 0.5
    assert _crumbs(values, k=40, gamma=10) == [0, 0, 0.5, 0, 0, 0.8, 0, 0, 0.6, 0.7]
    # int(0.05 * 10) = 0 outliers: the four largest stay
    assert _crumbs(values, k=40, gamma=5) == [0, -0.9, 0, 0, 0, 0.8, 0, 0, 0.6, 0.7]
    # beta + gamma > 1: fewer outliers (10 - 9 = 1), so that 9 are kept
    assert _crumbs(values, k=90, gamma=50) == [0.1, 0, 0.5, 0.3, -0.2, 0.8, 0.05, -0.4, 0.6, 0.7]
    # L1 rescale: the kept 0.8 + 0.7 + 0.6 + 0.5 = 2.6 scaled to the whole 4.55
    scaled = _crumbs(values, k=40, gamma=10, rescale="l1")
    assert scaled[5] == pytest.approx(0.8 * 4.55 / 2.6, abs=1e-6)


def test_gpt2_names_passthrough_renumbers_layers(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from mergekit_dpt.io import save_file

    monkeypatch.chdir(tmp_path)
    for name, fill in (("a", 1.0), ("b", 2.0)):
        tensors = {"transformer.wte.weight": torch.full((4, 2), fill),
                   "transformer.ln_f.weight": torch.full((2,), fill)}
        for i in range(3):
            tensors[f"transformer.h.{i}.attn.c_attn.weight"] = torch.full((2, 2), fill * 10 + i)
        save_file(tensors, f"{name}.safetensors")
    (tmp_path / "p.yml").write_text("merge_method: passthrough\nslices:\n"
                                    "  - sources:\n    - model: a.safetensors\n      layer_range: [0, 2]\n"
                                    "  - sources:\n    - model: b.safetensors\n      layer_range: [1, 3]\n")
    write_recipe(load_recipe("p.yml"), "out.safetensors")
    out = read_state(tmp_path / "out.safetensors")
    assert [float(out[f"transformer.h.{i}.attn.c_attn.weight"][0, 0]) for i in range(4)] == [10, 11, 21, 22]
    assert float(out["transformer.wte.weight"][0, 0]) == 1 and float(out["transformer.ln_f.weight"][0]) == 2


def test_summary_of_a_gradient_config_reports_only_shared_parameters(models: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """t varies by tensor in gradient-slerp: the summary (as the provenance) must not report one tensor's t."""
    monkeypatch.chdir(models)
    shutil.copy(EXAMPLES / "gradient-slerp.yml", models / "gradient-slerp.yml")
    summary = write_recipe(load_recipe("gradient-slerp.yml"), models / "out-summary", overwrite=True)
    with open_checkpoint(models / "out-summary") as ckpt:
        recorded = json.loads(ckpt.metadata()["mergekit_dpt"])["parameters"]
    assert "t" not in summary.parameters
    assert summary.parameters == recorded
