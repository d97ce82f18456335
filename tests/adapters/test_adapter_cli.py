"""``dptmerge extract --to-lora`` / ``extract`` / ``inspect`` on adapters: outputs and exit codes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from mergekit_dpt.adapters import open_adapter
from mergekit_dpt.cli import main
from mergekit_dpt.io import open_checkpoint, save_file
from tests.adapters.loras import load_base, load_peft_strict, make_adapter, save_base

pytest.importorskip("peft")


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("models")
    base = save_base(root / "base")
    gen = torch.Generator().manual_seed(4)
    with open_checkpoint(base) as ckpt:
        tuned = {}
        for key in ckpt.keys():
            value = ckpt.get_tensor(key)
            if "proj" in key:
                value = value + 0.1 * torch.randn(value.shape[0], 2, generator=gen) @ torch.randn(
                    2, value.shape[1], generator=gen)
            tuned[key] = value
    (root / "ft").mkdir()
    save_file(tuned, root / "ft" / "model.safetensors", {"format": "pt"})
    (root / "ft" / "config.json").write_text((base / "config.json").read_text())
    adapter = make_adapter(base, root / "adapter", r=4, lora_alpha=8, target_modules=["q_proj", "v_proj"])
    return {"base": base, "ft": root / "ft", "adapter": adapter}


def run(*args: str) -> object:
    return CliRunner().invoke(main, list(args), catch_exceptions=False)


def test_extract_to_lora_writes_a_folder_peft_loads(models: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "lora"
    result = run("extract", "--base", str(models["base"]), str(models["ft"]), "--to-lora", "2", "-o", str(out),
                 "--json")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    assert summary["total_error"] < 1e-5 and len(summary["target_modules"]) == 14
    merged = load_peft_strict(models["base"], out).merge_and_unload().state_dict()
    with open_checkpoint(models["ft"]) as ft:
        for key in ft.keys():
            assert torch.allclose(merged[key], ft.get_tensor(key), rtol=0, atol=1e-5), key
    text = run("extract", "--base", str(models["base"]), str(models["ft"]), "--to-lora", "1", "-o", str(out))
    assert text.exit_code == 0 and "relative error" in text.output


def test_extract_of_an_adapter_writes_its_task_vector(models: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "tau.safetensors"
    result = run("extract", "--base", str(models["base"]), str(models["adapter"]), "-o", str(out))
    assert result.exit_code == 0, result.output
    with open_checkpoint(models["base"]) as base, open_adapter(models["adapter"], base) as store, \
            open_checkpoint(out) as tau:
        assert tau.keys() == store.keys()
        for key in store.adapted_keys:
            assert torch.equal(tau.get_tensor(key), store.get_tensor(key))
        assert json.loads(tau.metadata()["mergekit_dpt"])["kind"] == "task_vector"


def test_inspect_shows_config_and_adapted_modules(models: dict[str, Path]) -> None:
    result = run("inspect", str(models["adapter"]), "--json")
    assert result.exit_code == 0, result.output
    info = json.loads(result.output)
    assert info["config"]["r"] == 4 and info["variant"] == "LoRA"
    assert [m["base_tensor"] for m in info["modules"]] == [
        f"model.layers.{i}.self_attn.{p}_proj.weight" for i in (0, 1) for p in ("q", "v")]
    assert {m["scale"] for m in info["modules"]} == {2.0}
    text = run("inspect", str(models["adapter"]))
    assert text.exit_code == 0 and "adapts 4 base tensor(s)" in text.output and "q_proj" in text.output


def test_exit_codes_for_bad_inputs(models: dict[str, Path], tmp_path: Path) -> None:
    usage = run("extract", "--base", str(models["base"]), str(models["ft"]), "--lora-min-energy", "0.9",
                "-o", str(tmp_path / "x"))
    assert usage.exit_code == 2 and "--to-lora" in usage.output
    assert run("extract", str(models["adapter"]), "-o", str(tmp_path / "y")).exit_code == 2  # no --base
    assert run("extract", "--base", str(models["base"]), str(models["ft"]), "--to-lora", "0",
               "-o", str(tmp_path / "x")).exit_code == 2
    wide = save_base(tmp_path / "wide", hidden=24)
    mismatch = run("extract", "--base", str(wide), str(models["adapter"]), "--to-lora", "2", "-o", str(tmp_path / "z"))
    assert mismatch.exit_code == 1
    assert str(models["adapter"]) in mismatch.output and "lora_A" in mismatch.output and str(wide) in mismatch.output
    assert not (tmp_path / "z").exists() and not (tmp_path / "x").exists()
    to_input = run("extract", "--base", str(models["base"]), str(models["ft"]), "--to-lora", "2",
                   "-o", str(models["ft"]))
    assert to_input.exit_code == 1 and "input" in to_input.output
    assert load_base(models["ft"]) is not None  # the input is untouched


def test_min_energy_picks_the_true_rank(models: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "lora"
    result = run("extract", "--base", str(models["base"]), str(models["ft"]), "--to-lora", "8",
                 "--lora-min-energy", "0.99999", "-o", str(out), "--json")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    assert {t["rank"] for t in summary["tensors"] if t["route"] == "lora"} == {2}  # the fine-tune's deltas are rank 2
    assert json.loads((out / "adapter_config.json").read_text())["r"] == 2
