"""``dptmerge inspect | extract | analyze`` through click's CliRunner, including every error path."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import safetensors.torch
import torch
from click.testing import CliRunner

from mergekit_dpt.cli import main
from tests.helpers import perturb, random_model, write


@pytest.fixture()
def files(tmp_path: Path) -> dict[str, Path]:
    base = random_model(0)
    return {
        "dir": tmp_path,
        "base": write(tmp_path / "base.safetensors", base),
        "plan": write(tmp_path / "plan.safetensors", perturb(base, 1)),
        "pred": write(tmp_path / "pred.safetensors", perturb(base, 2)),
    }


def run(*args: str | Path, ok: bool = True):
    result = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=not ok)
    if ok:
        assert result.exit_code == 0, result.output
    return result


def test_inspect_table_and_json(files: dict[str, Path]) -> None:
    out = run("inspect", files["base"]).output
    assert "layers.0" in out and "parameters" in out
    data = json.loads(run("inspect", files["base"], "--json").output)
    assert data["num_params"] == 20 * 8 + 2 * (256 + 16) + 64
    assert {g["name"] for g in data["groups"]} == {"embeddings", "layers.0", "layers.1", "head"}


def test_extract_then_analyze_equals_on_the_fly(files: dict[str, Path]) -> None:
    d = files["dir"]
    for task in ("plan", "pred"):
        run("extract", "--base", files["base"], files[task], "-o", d / f"tau_{task}.safetensors")
    a = json.loads(run("analyze", d / "tau_plan.safetensors", d / "tau_pred.safetensors", "--json").output)
    b = json.loads(run("analyze", "--base", files["base"], files["plan"], files["pred"], "--json",
                       "--names", "tau_plan,tau_pred").output)
    strip = lambda r: {k: v for k, v in r.items() if k != "inputs"}  # noqa: E731
    assert strip(a) == strip(b)
    assert [r["k"] for r in a["results"]] == [1.0, 10.0, 25.0, 50.0]
    text = run("analyze", d / "tau_plan.safetensors", d / "tau_pred.safetensors", "--k", "10,50").output
    assert "Overlap(K)" in text and "layers.1" in text


def test_analyze_three_tasks_and_plot(files: dict[str, Path]) -> None:
    third = write(files["dir"] / "third.safetensors", perturb(random_model(0), 3))
    png = files["dir"] / "fig.png"
    out = run("analyze", "--base", files["base"], files["plan"], files["pred"], third, "--plot", png).output
    assert "pairwise overlap" in out and png.stat().st_size > 1000


def test_allow_missing_says_what_was_left_out(files: dict[str, Path]) -> None:
    base = random_model(0)
    partial = {k: v for k, v in perturb(base, 5).items() if k != "head.weight"}
    p = write(files["dir"] / "partial.safetensors", partial)
    err = run("analyze", "--base", files["base"], files["plan"], p, ok=False)
    assert err.exit_code == 1 and "head.weight" in err.output and "--allow-missing" in err.output
    data = json.loads(run("analyze", "--base", files["base"], files["plan"], p, "--allow-missing", "--json").output)
    assert data["skipped"] == ["head.weight"]
    assert "left out" in run("analyze", "--base", files["base"], files["plan"], p, "--allow-missing").output


def _expect_error(args: list, *needles: str) -> None:
    result = run(*args, ok=False)
    assert result.exit_code == 1, result.output
    assert "Error:" in result.output
    for needle in needles:
        assert needle in result.output, (needle, result.output)


def test_error_paths_exit_1_naming_file_and_tensor(files: dict[str, Path]) -> None:
    d = files["dir"]
    _expect_error(["analyze", d / "nope.safetensors", files["plan"], "--base", files["base"]], "nope.safetensors")
    text = d / "notes.safetensors"
    text.write_text("this is not a checkpoint")
    _expect_error(["inspect", text], "notes.safetensors")
    truncated = d / "cut.safetensors"
    truncated.write_bytes(files["plan"].read_bytes()[:-100])
    _expect_error(["analyze", "--base", files["base"], truncated, files["pred"]], "cut.safetensors")
    empty = d / "empty.safetensors"
    safetensors.torch.save_file({}, str(empty))
    _expect_error(["inspect", empty], "empty.safetensors")
    shape = random_model(0)
    shape["head.weight"] = torch.zeros(5, 16)
    _expect_error(["analyze", "--base", files["base"], files["plan"], write(d / "shape.safetensors", shape)],
                  "head.weight", "shape.safetensors")
    nan = perturb(random_model(0), 1)
    nan["layers.1.attn.weight"][3, 3] = float("nan")
    bad = write(d / "nan.safetensors", nan)
    _expect_error(["analyze", "--base", files["base"], bad, files["pred"]], "layers.1.attn.weight", "nan.safetensors")
    _expect_error(["extract", "--base", files["base"], bad, "-o", d / "t.safetensors"], "layers.1.attn.weight")
    assert not (d / "t.safetensors").exists()
    run("analyze", "--base", files["base"], bad, files["pred"], "--allow-nonfinite")
    _expect_error(["analyze", "--base", files["base"], files["plan"], files["pred"], "--k", "0,10"], "outside")
    _expect_error(["analyze", "--base", files["base"], files["plan"], files["pred"], "--k", "150"], "outside")
    _expect_error(["analyze", files["plan"], files["pred"]], "look like fine-tuned weights", "--base")


def test_task_vector_with_another_base_is_refused(files: dict[str, Path]) -> None:
    d = files["dir"]
    run("extract", "--base", files["base"], files["plan"], "-o", d / "tau.safetensors")
    other = write(d / "other_base.safetensors", random_model(9))
    _expect_error(["analyze", "--base", other, d / "tau.safetensors", files["pred"]], "tau.safetensors", "base")
    run("analyze", "--base", files["base"], d / "tau.safetensors", files["pred"])  # the right base is fine


def test_mixed_dtypes_are_fine(files: dict[str, Path]) -> None:
    half = {k: v.to(torch.bfloat16) for k, v in perturb(random_model(0), 4).items()}
    run("analyze", "--base", files["base"], files["plan"], write(files["dir"] / "bf16.safetensors", half))


def test_usage_errors_exit_2(files: dict[str, Path]) -> None:
    assert run("analyze", ok=False).exit_code == 2
    assert run("analyze", files["plan"], ok=False).exit_code == 2
    assert run("analyze", files["plan"], files["pred"], "--scope", "nope", ok=False).exit_code == 2
    assert run("extract", files["plan"], ok=False).exit_code == 2  # --base and -o are required
    assert run("frobnicate", ok=False).exit_code == 2


def test_extract_never_overwrites_an_input(files: dict[str, Path]) -> None:
    before = files["plan"].read_bytes()
    _expect_error(["extract", "--base", files["base"], files["plan"], "-o", files["plan"]], "plan.safetensors")
    assert files["plan"].read_bytes() == before


def test_inspect_counts_tied_weights_once(tmp_path: Path) -> None:
    model = torch.nn.Sequential(torch.nn.Embedding(10, 4), torch.nn.Linear(4, 10, bias=False))
    model[1].weight = model[0].weight
    torch.save({"state_dict": model.state_dict(), "epoch": 3}, tmp_path / "tied.ckpt")
    data = json.loads(run("inspect", tmp_path / "tied.ckpt", "--json").output)
    assert data["num_params"] == 40 and data["bytes"] == 160 and data["dtypes"] == {"float32": 40}
    assert data["aliases"] == {"1.weight": "0.weight"} and sum(g["num_params"] for g in data["groups"]) == 40
    assert "tied to 0.weight" in run("inspect", tmp_path / "tied.ckpt").output


def test_analyze_counts_tied_weights_once(tmp_path: Path) -> None:
    paths = []
    for seed in (0, 1, 2):
        torch.manual_seed(seed)
        model = torch.nn.Sequential(torch.nn.Embedding(10, 4), torch.nn.Linear(4, 10, bias=False))
        model[1].weight = model[0].weight
        paths.append(tmp_path / f"m{seed}.pt")
        torch.save(model.state_dict(), paths[-1])
    data = json.loads(run("analyze", "--base", paths[0], paths[1], paths[2], "--json").output)
    assert data["num_params"] == 40 and data["group_order"] == ["0"]
