"""``dptmerge merge`` and ``dptmerge methods`` through click's CliRunner."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from mergekit_dpt.cli import main
from mergekit_dpt.io import open_checkpoint
from mergekit_dpt.merge import merge
from mergekit_dpt.merge.masks import mask_metadata
from tests.merge.mergehelpers import checkpoint_set, random_model, write


@pytest.fixture
def files(tmp_path: Path) -> tuple[Path, Path, Path]:
    return checkpoint_set(tmp_path)


def run(*args: str) -> str:
    result = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result.output


def test_merge_sparse_as_in_the_paper(files: tuple[Path, Path, Path], tmp_path: Path) -> None:
    base, plan, pred = files
    out = tmp_path / "merged.safetensors"
    text = run("merge", "--method", "sparse", "--k", "1", "--base", base, plan, pred, "-o", out)
    assert "merged 8 tensors" in text
    expected = merge("sparse", base, [plan, pred], k=1).to_dict()
    with open_checkpoint(out) as ckpt:
        assert all(torch.equal(ckpt.get_tensor(k), expected[k]) for k in expected)


def test_merge_json_summary_and_parameters(files: tuple[Path, Path, Path], tmp_path: Path) -> None:
    base, plan, pred = files
    text = run("merge", "-m", "ties", "--k", "30", "--lambda", "0.5", "-p", "scope=tensor", "-p", "disjoint=sum",
               "--weights", "1,0.5", "--seed", "2", "--dtype", "bfloat16", "--json", "--base", base, plan, pred,
               "-o", tmp_path / "out")
    summary = json.loads(text)
    assert summary["method"] == "ties" and summary["parameters"]["lambda"] == 0.5
    assert summary["parameters"]["disjoint"] == "sum" and summary["tensors_merged"] == 8
    with open_checkpoint(tmp_path / "out") as ckpt:
        assert ckpt.dtype("head.weight") == torch.bfloat16


def test_merge_with_a_recipe_and_a_mask(files: tuple[Path, Path, Path], tmp_path: Path) -> None:
    base, plan, pred = files
    mask = {k: torch.ones(v.shape, dtype=torch.bool) for k, v in random_model(0).items()}
    write(tmp_path / "plan_mask.safetensors", mask, mask_metadata(task="plan"))
    (tmp_path / "r.toml").write_text('method = "localize_stitch"\nbase = "base.safetensors"\n[parameters]\nk = 10\n'
                                     '[[inputs]]\npath = "plan.safetensors"\nmask = "plan_mask.safetensors"\n'
                                     '[[inputs]]\npath = "pred.safetensors"\n')
    run("merge", "--recipe", tmp_path / "r.toml", "-o", tmp_path / "a.safetensors", "-q")
    run("merge", "--method", "localize_stitch", "--k", "10", "--mask", f"plan={tmp_path / 'plan_mask.safetensors'}",
        "--base", base, plan, pred, "-o", tmp_path / "b.safetensors")
    with open_checkpoint(tmp_path / "a.safetensors") as a, open_checkpoint(tmp_path / "b.safetensors") as b:
        assert all(torch.equal(a.get_tensor(k), b.get_tensor(k)) for k in a.keys())


def test_mergekit_yaml_from_the_cli(files: tuple[Path, Path, Path], tmp_path: Path) -> None:
    base, plan, pred = files
    (tmp_path / "m.yml").write_text(f"merge_method: ties\nbase_model: {base}\nmodels:\n"
                                    f"  - model: {plan}\n    parameters: {{weight: 1.0, density: 0.2}}\n"
                                    f"  - model: {pred}\n    parameters: {{weight: 1.0, density: 0.2}}\n"
                                    "parameters: {normalize: true}\ndtype: float32\n")
    run("merge", "--recipe", tmp_path / "m.yml", "-o", tmp_path / "m.safetensors")
    assert (tmp_path / "m.safetensors").is_file()


@pytest.mark.parametrize(("args", "code", "message"), [
    (["--method", "tie"], 1, "unknown merge method 'tie'"),
    (["--method", "ties", "-p", "density=0.2"], 1, "no parameter 'density'"),
    (["--method", "sparse", "--k", "0"], 1, r"outside (0, 100]"),
    (["--method", "sparse", "--k", "101"], 1, r"outside (0, 100]"),
    (["--method", "ties", "-p", "oops"], 2, "KEY=VALUE"),
    (["--method", "ties", "--k", "5", "-p", "k=6"], 2, "either as --k"),
    (["--method", "ties", "--mask", "nofile"], 2, "TASK=FILE"),
])
def test_bad_options(files: tuple[Path, Path, Path], tmp_path: Path, args: list[str], code: int, message: str) -> None:
    base, plan, pred = files
    result = CliRunner().invoke(main, ["merge", *args, "--base", str(base), str(plan), str(pred),
                                       "-o", str(tmp_path / "x.safetensors")])
    assert result.exit_code == code and message in result.output
    assert not (tmp_path / "x.safetensors").exists()


def test_usage_errors_and_file_errors(files: tuple[Path, Path, Path], tmp_path: Path) -> None:
    base, plan, _ = files
    runner = CliRunner()
    assert runner.invoke(main, ["merge", "--method", "ties", str(plan)]).exit_code == 2  # no -o
    assert runner.invoke(main, ["merge", str(plan), "-o", "x.safetensors"]).exit_code == 2  # no method
    same = runner.invoke(main, ["merge", "-m", "ties", "--base", str(base), str(plan), "-o", str(plan)])
    assert same.exit_code == 1 and "overwrite the input" in same.output
    gone = runner.invoke(main, ["merge", "-m", "ties", "--base", str(tmp_path / "nope.safetensors"), str(plan),
                                "-o", str(tmp_path / "y.safetensors")])
    assert gone.exit_code == 1 and "nope.safetensors" in gone.output


def test_methods_list_and_show() -> None:
    listing = json.loads(run("methods", "list", "--json"))
    names = [m["name"] for m in listing]
    for name in ("linear", "task_arithmetic", "ties", "dare_ties", "sparse", "localize_stitch", "tswitch",
                 "breadcrumbs", "della", "consensus"):
        assert name in names
    assert "sparse" in run("methods", "list")
    shown = json.loads(run("methods", "show", "sparse", "--json"))
    assert {p["name"] for p in shown["parameters"]} == {"k", "scope", "overlap", "rule", "lambda", "dpt_masks"}
    text = run("methods", "show", "ties")
    assert "zero_sign" in text and "Yadav" in text
    missing = CliRunner().invoke(main, ["methods", "show", "nope"])
    assert missing.exit_code == 1 and "known methods" in missing.output


def test_help_lists_the_options() -> None:
    text = run("merge", "--help")
    for option in ("--method", "--k", "--lambda", "--weights", "--recipe", "--mask", "--dtype", "--max-shard-size",
                   "--include", "--exclude", "--allow-missing", "--json", "--quiet", "--seed"):
        assert option in text


def test_per_input_values_are_written_by_task_name(files: tuple[Path, Path, Path], tmp_path: Path) -> None:
    base, plan, pred = files
    out = tmp_path / "m.safetensors"
    summary = json.loads(run("merge", "-m", "sparse", "--k", "pred=10,plan=1", "--json", "--base", base, plan, pred,
                             "-o", out))
    assert summary["parameters"]["k"] == [1.0, 10.0]  # input order, whatever the order written
    expected = merge("sparse", base, [plan, pred], k=(1, 10)).to_dict()
    with open_checkpoint(out) as ckpt:
        assert all(torch.equal(ckpt.get_tensor(k), expected[k]) for k in expected)
    for bad, said in (("1,10", "by task name, e.g. plan=1,pred=10"), ("plan=1,prd=10", "unknown: prd; missing: pred")):
        result = CliRunner().invoke(main, ["merge", "-m", "sparse", "--k", bad, "--base", str(base), str(plan),
                                           str(pred), "-o", str(out)])
        assert result.exit_code == 2 and said in result.output, result.output
