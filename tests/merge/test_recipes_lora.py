"""``model: MODEL+LORA`` in mergekit configs (and ``adapter =`` in TOML recipes) against peft's merge_and_unload."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.io import open_checkpoint
from mergekit_dpt.merge.recipes import load_recipe, parse_mergekit_yaml, write_recipe
from tests.merge.mergehelpers import read_state, slerp64

EXAMPLES = Path(__file__).parent / "mergekit_examples"


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """llama2 and orca (tiny Llamas), a LoRA adapter of llama2 with non-zero B (``adapter``, the fixtures'
    ``lora-llama2``), and peft's merge_and_unload() of it (``merged``)."""
    pytest.importorskip("transformers")
    peft = pytest.importorskip("peft")
    from transformers import AutoModelForCausalLM

    from tests.merge.mergekit_examples.models import build_models

    root = tmp_path_factory.mktemp("lora")
    build_models(root, ("llama2", "orca", "lora-llama2"))
    (root / "adapter").symlink_to(root / "lora-llama2")
    model = AutoModelForCausalLM.from_pretrained(root / "llama2")
    merged = peft.PeftModel.from_pretrained(model, root / "lora-llama2").merge_and_unload()
    merged.save_pretrained(root / "merged", safe_serialization=True)
    return root




def _run(folder: Path, name: str, text: str, monkeypatch: pytest.MonkeyPatch) -> dict[str, torch.Tensor]:
    monkeypatch.chdir(folder)
    (folder / name).write_text(text)
    out = folder / f"out-{name}"
    write_recipe(load_recipe(name), out, overwrite=True)
    return read_state(out)


def test_the_adapter_changes_the_model(folder: Path) -> None:
    base, merged = read_state(folder / "llama2"), read_state(folder / "merged")
    changed = [k for k in base if not torch.equal(base[k], merged[k])]
    assert changed and all(any(m in k for m in ("q_proj", "v_proj", "up_proj")) for k in changed)


def test_slerp_of_a_model_and_base_plus_adapter_equals_the_merged_model(folder: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    text = ("slices:\n  - sources:\n      - model: orca\n        layer_range: [0, 6]\n"
            "      - model: llama2+adapter\n        layer_range: [0, 6]\nmerge_method: slerp\nbase_model: orca\n"
            "parameters:\n  t:\n    - filter: self_attn\n      value: [0, 1]\n    - value: 0.3\ndtype: float32\n")
    out = _run(folder, "lora-slerp.yml", text, monkeypatch)
    orca, merged = read_state(folder / "orca"), read_state(folder / "merged")
    assert set(out) == set(orca)
    for key in orca:
        parts = key.split(".")
        t = int(parts[parts.index("layers") + 1]) / 5 if "self_attn" in key else 0.3
        expected = slerp64(t, orca[key], merged[key]).float()
        assert torch.allclose(out[key], expected, atol=1e-6, rtol=0), key


def test_lora_slerp_fixture(folder: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = _run(folder, "lora-slerp.yml", (EXAMPLES / "lora-slerp.yml").read_text(), monkeypatch)
    orca, merged = read_state(folder / "orca"), read_state(folder / "merged")
    for key in orca:
        parts = key.split(".")
        t = 0.3
        if "self_attn" in key:
            x = int(parts[parts.index("layers") + 1]) / 5 * 2  # t (n - 1) over the anchors [0, 0.5, 1]
            t = (1 - (x - int(x))) * [0, 0.5, 1][int(x)] + (x - int(x)) * [0, 0.5, 1][min(int(x) + 1, 2)]
        expected = slerp64(t, orca[key], merged[key]).float()
        assert torch.allclose(out[key], expected, atol=1e-6, rtol=0), key


def test_linear_with_the_adapted_model_as_base(folder: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    text = ("models:\n  - model: llama2+adapter\n    parameters: {weight: 0.7}\n  - model: orca\n"
            "    parameters: {weight: 0.3}\nmerge_method: linear\ndtype: float32\n")
    out = _run(folder, "lora-linear.yml", text, monkeypatch)
    orca, merged = read_state(folder / "orca"), read_state(folder / "merged")
    for key in orca:
        expected = (0.7 * merged[key].double() + 0.3 * orca[key].double()).float()
        assert torch.allclose(out[key], expected, atol=1e-6, rtol=0), key


def test_task_arithmetic_delta_is_the_adapted_model_minus_the_merge_base(folder: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """The adapter applies to the model before '+' (orca here), not to base_model (llama2)."""
    text = ("models:\n  - model: orca+adapter\n    parameters: {weight: 0.5}\nmerge_method: task_arithmetic\n"
            "base_model: llama2\ndtype: float32\n")
    out = _run(folder, "lora-ta.yml", text, monkeypatch)
    base, orca, merged = read_state(folder / "llama2"), read_state(folder / "orca"), read_state(folder / "merged")
    for key in base:
        lora_delta = merged[key].double() - base[key].double()  # the adapter's delta, as peft forms it
        expected = base[key].double() + 0.5 * (orca[key].double() + lora_delta - base[key].double())
        assert torch.allclose(out[key], expected.float(), atol=1e-6, rtol=0), key


def test_toml_adapter_key(folder: Path) -> None:
    (folder / "lora.toml").write_text('method = "linear"\n[parameters]\nnormalize = true\n'
                                      '[[inputs]]\npath = "orca"\nweight = 0.25\n'
                                      '[[inputs]]\npath = "llama2"\nadapter = "adapter"\nweight = 0.75\n')
    write_recipe(load_recipe(folder / "lora.toml"), folder / "out-toml", overwrite=True)
    out, orca, merged = read_state(folder / "out-toml"), read_state(folder / "orca"), read_state(folder / "merged")
    from mergekit_dpt.provenance import read_provenance

    with open_checkpoint(folder / "out-toml") as ckpt:
        record = read_provenance(ckpt.metadata())
    assert record is not None and record["recipe"]["format"] == "toml"
    assert record["recipe"]["document"]["inputs"][1]["adapter"] == "adapter"
    assert record["recipe"]["adapters"] == {"1": str(folder / "adapter")}
    for key in orca:
        expected = (0.25 * orca[key].double() + 0.75 * merged[key].double()).float()
        assert torch.allclose(out[key], expected, atol=1e-6, rtol=0), key


def test_bad_references_are_refused() -> None:
    with pytest.raises(ParameterError, match=r"one '\+' between two paths"):
        parse_mergekit_yaml("merge_method: linear\nmodels:\n  - model: a+b+c\n    parameters: {weight: 1}\n", "x.yml")
    with pytest.raises(ParameterError, match=r"x\.yml.*one '\+'"):
        parse_mergekit_yaml("merge_method: linear\nmodels:\n  - model: a+\n    parameters: {weight: 1}\n", "x.yml")


def test_cli_runs_a_config_with_an_adapter_and_records_it(folder: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from click.testing import CliRunner

    from mergekit_dpt.cli import main
    from mergekit_dpt.provenance import read_provenance

    monkeypatch.chdir(folder)
    (folder / "cli.yml").write_text("merge_method: slerp\nbase_model: orca\nmodels:\n  - model: orca\n"
                                    "  - model: llama2+adapter\nparameters: {t: 0.5}\ndtype: float32\n")
    result = CliRunner().invoke(main, ["merge", "--recipe", "cli.yml", "-o", "out-cli", "-q"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    orca, merged = read_state(folder / "orca"), read_state(folder / "merged")
    out = read_state(folder / "out-cli")
    key = "model.layers.2.self_attn.q_proj.weight"
    assert torch.allclose(out[key], slerp64(0.5, orca[key], merged[key]).float(), atol=1e-6, rtol=0)
    with open_checkpoint(folder / "out-cli") as ckpt:
        record = read_provenance(ckpt.metadata())
    assert record is not None
    adapted = record["recipe"]["models"]["llama2+adapter"]
    assert adapted["model"] == "llama2" and adapted["adapter"] == "adapter" and adapted["fingerprint"]
    assert record["recipe"]["models"]["orca"]["fingerprint"] != adapted["fingerprint"]


def test_toml_adapter_key_through_the_cli(folder: Path) -> None:
    """`dptmerge merge --recipe lora.toml` merges the adapted model as the library call does."""
    from click.testing import CliRunner

    from mergekit_dpt.cli import main

    (folder / "lora-cli.toml").write_text('method = "task_arithmetic"\nbase = "llama2"\n'
                                          '[[inputs]]\npath = "orca"\n'
                                          '[[inputs]]\npath = "llama2"\nadapter = "adapter"\n')
    write_recipe(load_recipe(folder / "lora-cli.toml"), folder / "out-lib", overwrite=True)
    result = CliRunner().invoke(main, ["merge", "--recipe", str(folder / "lora-cli.toml"), "-o",
                                       str(folder / "out-cli"), "-q"])
    assert result.exit_code == 0, result.output
    lib, cli, base, merged = (read_state(folder / n) for n in ("out-lib", "out-cli", "llama2", "merged"))
    orca = read_state(folder / "orca")
    for key in lib:
        assert torch.equal(lib[key], cli[key]), key
        expected = orca[key].double() + merged[key].double() - base[key].double()  # base + both deltas
        assert torch.allclose(cli[key].double(), expected, atol=1e-5), key
