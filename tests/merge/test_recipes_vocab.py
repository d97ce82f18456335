"""tokenizer_source (rows re-indexed by token), the Phi-2 fixture, and the provenance of per-tensor configs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.io import open_checkpoint
from mergekit_dpt.merge.recipes import load_recipe, write_recipe
from mergekit_dpt.provenance import read_provenance
from tests.merge.mergehelpers import read_state, slerp64

EXAMPLES = Path(__file__).parent / "mergekit_examples"
VOCAB = ("model.embed_tokens.weight", "lm_head.weight")


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("transformers")
    pytest.importorskip("tokenizers")
    from tests.merge.mergekit_examples.models import build_models

    folder = tmp_path_factory.mktemp("vocab")
    build_models(folder, ("llama2", "orca", "chatml", "hermes", "phi2-a", "phi2-b"))
    return folder



def _vocab(folder: Path) -> dict[str, int]:
    doc = json.loads((folder / "tokenizer.json").read_text())
    return dict(doc["model"]["vocab"])


def _run(models: Path, fixture: str, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.chdir(models)
    shutil.copy(EXAMPLES / fixture, models / fixture)
    out = models / ("out-" + fixture.removesuffix(".yml"))
    write_recipe(load_recipe(fixture), out, overwrite=True)
    return out


def _row(models: Path, model: str, key: str, token: str) -> torch.Tensor | None:
    vocab = _vocab(models / model)
    return read_state(models / model)[key][vocab[token]].double() if token in vocab else None


def test_tokenizer_source_base_takes_the_base_row_for_missing_tokens(models: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    out = _run(models, "tokenizer-base.yml", monkeypatch)
    merged = read_state(out)
    out_vocab = _vocab(models / "llama2")
    assert json.loads((out / "config.json").read_text())["vocab_size"] == len(out_vocab)
    assert _vocab(out) == out_vocab
    lacking = [t for t in out_vocab if t not in _vocab(models / "chatml")]
    assert lacking == ["w61", "w62", "w63"]
    for key in VOCAB:
        for token, i in out_vocab.items():
            base = _row(models, "llama2", key, token)
            orca = _row(models, "orca", key, token)
            chatml = _row(models, "chatml", key, token)
            assert base is not None and orca is not None
            chatml = base if chatml is None else chatml  # base and orca have it: the base's row (mergekit)
            expected = base + 0.6 * (orca - base) + 0.4 * (chatml - base)
            assert torch.allclose(merged[key][i].double(), expected, atol=1e-6, rtol=0), (key, token)


def test_tokenizer_source_model_maps_rows_by_token(models: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = _run(models, "tokenizer-model.yml", monkeypatch)
    merged = read_state(out)
    out_vocab = _vocab(models / "chatml")
    assert _vocab(out) == out_vocab and merged["lm_head.weight"].shape[0] == len(out_vocab)
    weights = {"orca": 0.5, "chatml": 0.3, "hermes": 0.2}
    for key in VOCAB:
        for token, i in out_vocab.items():
            rows = {m: _row(models, m, key, token) for m in weights}
            holders = [r for r in rows.values() if r is not None]
            if len(holders) == 1:
                fill = holders[0]  # only one model has it (<|x|>): that model's row
            else:
                fill = sum(holders, torch.zeros_like(holders[0])) / len(holders)  # no base: the mean
            expected = sum(w * (rows[m] if rows[m] is not None else fill) for m, w in weights.items())
            assert torch.allclose(merged[key][i].double(), expected, atol=1e-6, rtol=0), (key, token)
    assert not torch.equal(merged["model.layers.0.mlp.up_proj.weight"], read_state(models / "orca")[
        "model.layers.0.mlp.up_proj.weight"])


def test_explain_says_rows_are_mapped_by_token(models: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from mergekit_dpt.merge.recipes import explain

    monkeypatch.chdir(models)
    shutil.copy(EXAMPLES / "tokenizer-model.yml", models / "tokenizer-model.yml")
    assert "tokenizer_source chatml: 64 tokens; embedding and LM-head rows re-indexed" in explain("tokenizer-model.yml")


def test_tokenizer_source_union_is_refused(models: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(models)
    (models / "u.yml").write_text("merge_method: linear\nmodels:\n  - model: orca\n    parameters: {weight: 1}\n"
                                  "tokenizer_source: union\n")
    with pytest.raises(ParameterError, match=r"u\.yml: tokenizer_source: union"):
        load_recipe("u.yml")



def _grad(anchors: list[float], t: float) -> float:
    x = t * (len(anchors) - 1)
    i, f = int(x), x - int(x)
    return (1 - f) * anchors[i] + f * anchors[min(i + 1, len(anchors) - 1)]


def _phi_t(name: str) -> float:
    """phi2-slerp.yml by hand: two slices of 3 layers (t = i / 2 inside each), Phi-2 names in the filters."""
    parts = name.split(".")
    t = (int(parts[parts.index("layers") + 1]) % 3) / 2 if "layers" in parts else 0.0
    for key, anchors in (("self_attn", [0, 0.5, 0.3, 0.7, 1]), ("fc1", [1, 0.5, 0.7, 0.3, 0]), ("fc2", [0.8, 0.2]),
                         ("final_layernorm", [0.1])):
        if key in name:
            return _grad(anchors, t)
    return 0.5


def test_phi2_slerp_with_slices_and_phi_names(models: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = read_state(_run(models, "phi2-slerp.yml", monkeypatch))
    a, b = read_state(models / "phi2-a"), read_state(models / "phi2-b")
    assert set(out) == set(a) and "lm_head.bias" in out and "model.layers.5.mlp.fc2.bias" in out
    for key in a:
        expected = slerp64(_phi_t(key), a[key], b[key]).float()
        assert torch.allclose(out[key], expected, atol=1e-6, rtol=0), key


def test_provenance_records_every_parameter_group(models: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = _run(models, "phi2-slerp.yml", monkeypatch)
    with open_checkpoint(out) as ckpt:
        record = read_provenance(ckpt.metadata())
    assert record is not None
    recipe = record["recipe"]
    text = (EXAMPLES / "phi2-slerp.yml").read_bytes()
    import hashlib

    assert recipe["sha256"] == hashlib.sha256(text).hexdigest() and recipe["format"] == "mergekit"
    assert recipe["document"]["parameters"]["t"][2] == {"filter": "fc2", "value": [0.8, 0.2]}
    assert set(recipe["models"]) == {"phi2-a", "phi2-b"} and all(m["fingerprint"] for m in recipe["models"].values())
    by_tensor = {name: g["parameters"]["t"] for g in recipe["groups"] for name in g["tensors"]}
    assert set(by_tensor) == set(read_state(out))  # every merged tensor in exactly one group
    for name, t in by_tensor.items():
        assert t == pytest.approx(_phi_t(name), abs=1e-12), name
    assert "t" not in record["parameters"]  # it varies: only the shared values stay at the top level
