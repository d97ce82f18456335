"""Hostile and careless recipes: one Error line naming the recipe, never a traceback, a hang or a guess."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.adversarial.contract import assert_user_error, cli, sha256_of, temp_leftovers

pytest.importorskip("yaml")

BILLION_LAUGHS = """\
a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]
b: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a]
c: &c [*b, *b, *b, *b, *b, *b, *b, *b, *b]
d: &d [*c, *c, *c, *c, *c, *c, *c, *c, *c]
e: &e [*d, *d, *d, *d, *d, *d, *d, *d, *d]
f: &f [*e, *e, *e, *e, *e, *e, *e, *e, *e]
g: &g [*f, *f, *f, *f, *f, *f, *f, *f, *f]
h: &h [*g, *g, *g, *g, *g, *g, *g, *g, *g]
merge_method: linear
models: *h
"""


def write(tmp_path: Path, name: str, text: str | bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


def run_recipe(recipe: Path, out: Path) -> object:
    return cli("merge", "--recipe", recipe, "-o", out)


@pytest.mark.parametrize(("name", "text", "named"), [
    ("tag.yml", "merge_method: !!python/object/apply:os.system ['echo pwned']\nmodels: []\n", "tag.yml"),
    ("laughs.yml", BILLION_LAUGHS, "laughs.yml"),
    ("typo.yml", "merge_method: ties\nbase_model: b.safetensors\nmodels:\n  - model: a.safetensors\n"
                 "    parameters: {desnity: 0.5, weight: 1}\n", "desnity"),
    ("typo.toml", 'method = "sparse"\nbase = "b.safetensors"\nouptut = "x"\n[[inputs]]\npath = "a.safetensors"\n',
     "ouptut"),
    ("broken.toml", 'method = "sparse\n', "broken.toml"),
    ("list.yml", "- 1\n- 2\n", "list.yml"),
    ("binary.toml", b"\xff\xfe\x00garbage", "binary.toml"),
    ("empty.toml", "", "empty.toml"),
    ("recipe.json", "{}", "recipe.json"),
    ("missing.toml", 'method = "sparse"\nbase = "nope.safetensors"\n[[inputs]]\npath = "gone.safetensors"\n',
     "nope.safetensors"),
])
def test_bad_recipes_are_one_clear_error(tmp_path: Path, name: str, text: str, named: str) -> None:
    recipe = write(tmp_path, name, text)
    before = sha256_of([recipe])
    assert_user_error(run_recipe(recipe, tmp_path / "out.safetensors"), named)
    assert sha256_of([recipe]) == before and not (tmp_path / "out.safetensors").exists()
    assert temp_leftovers(tmp_path) == []


def test_a_recipe_that_is_a_folder_or_missing_is_an_error(tmp_path: Path) -> None:
    (tmp_path / "r.toml").mkdir()
    assert "r.toml" in assert_user_error(run_recipe(tmp_path / "r.toml", tmp_path / "o.safetensors"), code=2)
    assert_user_error(run_recipe(tmp_path / "absent.toml", tmp_path / "o.safetensors"), "absent.toml")


def test_a_fifo_recipe_does_not_hang(tmp_path: Path) -> None:
    fifo = tmp_path / "r.toml"
    os.mkfifo(fifo)
    proc = subprocess.run([sys.executable, "-m", "mergekit_dpt.cli", "merge", "--recipe", str(fifo), "-o",
                           str(tmp_path / "o.safetensors")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1 and "named pipe" in proc.stderr and "Traceback" not in proc.stderr


def test_a_huge_recipe_is_refused_without_reading_it(tmp_path: Path) -> None:
    recipe = tmp_path / "big.toml"
    with open(recipe, "wb") as f:
        f.truncate(50_000_000)  # sparse: costs no disk
    assert_user_error(run_recipe(recipe, tmp_path / "o.safetensors"), "big.toml", "bytes")


def _two_models(tmp_path: Path) -> None:
    import torch

    from mergekit_dpt.io import save_file

    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        tensors = {"model.embed_tokens.weight": torch.ones(4, 2), "model.layers.0.mlp.up_proj.weight": torch.ones(2, 2)}
        save_file(tensors, tmp_path / name / "model.safetensors")


@pytest.mark.parametrize(("text", "named"), [
    # the part after '+' is not a PEFT adapter: named, nothing written
    ("merge_method: slerp\nbase_model: a\nmodels:\n  - model: a\n  - model: b+a\nparameters: {t: 0.5}\n", "'b+a'"),
    ("merge_method: slerp\nbase_model: a\nmodels:\n  - model: a\n  - model: b+missing\nparameters: {t: 0.5}\n",
     "missing"),
    ("merge_method: slerp\nbase_model: a\nmodels:\n  - model: a\n  - model: b+c+d\nparameters: {t: 0.5}\n", "b+c+d"),
    # tokenizer_source needs tokenizer.json files to map rows by token
    ("merge_method: slerp\nbase_model: a\nmodels:\n  - model: a\n  - model: b\nparameters: {t: 0.5}\n"
     "tokenizer_source: b\n", "tokenizer.json"),
])
def test_bad_adapters_and_tokenizers_are_one_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                         text: str, named: str) -> None:
    _two_models(tmp_path)
    monkeypatch.chdir(tmp_path)
    recipe = write(tmp_path, "r.yml", text)
    before = sha256_of([tmp_path / "a", tmp_path / "b"])
    assert_user_error(run_recipe(recipe, tmp_path / "out"), named)
    assert sha256_of([tmp_path / "a", tmp_path / "b"]) == before and not (tmp_path / "out").exists()
    assert temp_leftovers(tmp_path) == []


def test_a_toml_adapter_that_is_not_one_is_an_error(tmp_path: Path) -> None:
    _two_models(tmp_path)
    recipe = write(tmp_path, "r.toml", 'method = "linear"\n[[inputs]]\npath = "a"\n[[inputs]]\npath = "b"\n'
                                       'adapter = "a"\n')
    assert_user_error(run_recipe(recipe, tmp_path / "out"))
    assert not (tmp_path / "out").exists()
