"""The output-replacement rule: an existing target is replaced only when this toolkit wrote it.

Issue 10, cases 1 and 2 (``merge -o models/`` and a recipe's ``output`` deleted a folder of the user's
checkpoints) and case 12 (``-o out.pt``), plus what the rule implies: single files, symlinks, our own
outputs, ``--overwrite`` keeping the old target aside, inputs never touched.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file as st_save_file

from mergekit_dpt.errors import OutputError
from mergekit_dpt.io import open_checkpoint, save_file
from mergekit_dpt.merge import merge
from tests.adversarial.contract import assert_no_traceback, assert_user_error, cli, sha256_of, temp_leftovers


def users_folder(folder: Path) -> dict[str, str]:
    """A folder of the user's own checkpoints (not written by us), as issue 10 describes it."""
    folder.mkdir()
    st_save_file({"w": torch.ones(3)}, str(folder / "my_finetune_A.safetensors"))
    st_save_file({"w": torch.zeros(3)}, str(folder / "my_finetune_B.safetensors"))
    (folder / "other.index.json").write_text('{"weight_map": {}}')
    return sha256_of([folder])


def merge_args(trio: tuple[Path, Path, Path], out: Path, *extra: object) -> list[object]:
    base, plan, pred = trio
    return ["merge", "--method", "task_arithmetic", "--base", base, plan, pred, "-o", out, *extra]


def test_merge_refuses_a_folder_of_the_users_checkpoints(trio: tuple[Path, Path, Path], tmp_path: Path) -> None:
    models = tmp_path / "models"
    before = users_folder(models)
    inputs = sha256_of(trio)
    line = assert_user_error(cli(*merge_args(trio, models)), models, "my_finetune_A.safetensors", "--overwrite")
    assert "did not write" in line
    assert sha256_of([models]) == before and sha256_of(trio) == inputs
    assert temp_leftovers(tmp_path) == []


def test_extract_refuses_a_folder_of_the_users_checkpoints(trio: tuple[Path, Path, Path], tmp_path: Path) -> None:
    base, plan, _ = trio
    models = tmp_path / "models"
    before = users_folder(models)
    assert_user_error(cli("extract", "--base", base, plan, "-o", models), models, "my_finetune_A.safetensors")
    assert sha256_of([models]) == before and temp_leftovers(tmp_path) == []


def test_a_recipes_output_follows_the_same_rule(trio: tuple[Path, Path, Path], tmp_path: Path) -> None:
    base, plan, pred = trio
    models = tmp_path / "models"
    before = users_folder(models)
    recipe = tmp_path / "shared.toml"
    recipe.write_text(f'method = "task_arithmetic"\nbase = "{base}"\noutput = "models"\n'
                      f'[[inputs]]\npath = "{plan}"\n[[inputs]]\npath = "{pred}"\n')
    assert_user_error(cli("merge", "--recipe", recipe), models, "my_finetune_A.safetensors")
    assert sha256_of([models]) == before
    recipe.write_text(recipe.read_text().replace('output = "models"', 'output = "models"\noverwrite = true'))
    assert_user_error(cli("merge", "--recipe", recipe), "overwrite")  # a recipe cannot ask for it
    assert sha256_of([models]) == before


def test_overwrite_moves_the_old_folder_aside_and_never_deletes_it(trio: tuple[Path, Path, Path],
                                                                   tmp_path: Path) -> None:
    models = tmp_path / "models"
    before = users_folder(models)
    outcome = cli(*merge_args(trio, models, "--overwrite"))
    assert outcome.exit_code == 0, outcome.stderr
    assert_no_traceback(outcome)
    backups = sorted(tmp_path.glob("models.replaced-*"))
    assert len(backups) == 1 and any(str(backups[0]) in w for w in outcome.warnings)
    assert {k.replace(str(backups[0]), str(models)): v for k, v in sha256_of(backups).items()} == before
    assert sorted(p.name for p in models.iterdir()) == ["model.safetensors"]


def test_our_own_folder_output_is_replaced_without_flags(trio: tuple[Path, Path, Path], tmp_path: Path) -> None:
    out = tmp_path / "merged"
    for _ in range(2):  # sharded, with an index: the second run replaces the first
        outcome = cli(*merge_args(trio, out, "--max-shard-size", "1KB"))
        assert outcome.exit_code == 0, outcome.stderr
    names = sorted(p.name for p in out.iterdir())
    assert "model.safetensors.index.json" in names and len(names) > 2
    assert list(tmp_path.glob("merged.replaced-*")) == [] and temp_leftovers(tmp_path) == []
    (out / "notes.txt").write_text("the user's notes")  # a file of the user's inside our output makes it theirs
    assert_user_error(cli(*merge_args(trio, out)), out, "notes.txt")
    assert (out / "notes.txt").read_text() == "the user's notes"


def test_a_shard_of_another_output_is_foreign(trio: tuple[Path, Path, Path], tmp_path: Path) -> None:
    out = tmp_path / "merged"
    assert cli(*merge_args(trio, out, "--max-shard-size", "1KB")).exit_code == 0
    save_file({"w": torch.ones(2)}, tmp_path / "x.safetensors")
    os.replace(tmp_path / "x.safetensors", out / "extra.safetensors")  # ours, but not of this output
    assert_user_error(cli(*merge_args(trio, out)), "extra.safetensors")


def test_an_existing_single_file_that_is_not_ours_is_refused(trio: tuple[Path, Path, Path], tmp_path: Path) -> None:
    target = tmp_path / "merged.safetensors"
    st_save_file({"w": torch.ones(3)}, str(target))
    before = sha256_of([target])
    assert_user_error(cli(*merge_args(trio, target)), target, "did not write")
    assert sha256_of([target]) == before
    outcome = cli(*merge_args(trio, target, "--overwrite"))
    assert outcome.exit_code == 0 and len(outcome.warnings) == 1, outcome.stderr
    (backup,) = tmp_path.glob("merged.safetensors.replaced-*")
    assert sha256_of([backup])[str(backup)] == before[str(target)]
    assert cli(*merge_args(trio, target)).exit_code == 0  # now ours: replaced without a flag


def test_a_symlink_at_the_target_is_refused(trio: tuple[Path, Path, Path], tmp_path: Path) -> None:
    elsewhere = tmp_path / "elsewhere.safetensors"
    save_file({"w": torch.ones(3)}, elsewhere)
    before = sha256_of([elsewhere])
    link = tmp_path / "link.safetensors"
    link.symlink_to(elsewhere)
    assert_user_error(cli(*merge_args(trio, link)), link, "symbolic link")
    assert sha256_of([elsewhere]) == before and link.is_symlink()


def test_inputs_are_refused_even_with_overwrite(trio: tuple[Path, Path, Path]) -> None:
    before = sha256_of(trio)
    assert_user_error(cli(*merge_args(trio, trio[1], "--overwrite")), trio[1], "input")
    assert_user_error(cli(*merge_args(trio, trio[0].parent, "--overwrite")), "input")
    assert sha256_of(trio) == before


@pytest.mark.parametrize("name", ["out.pt", "out.bin", "out.pth", "out.ckpt", "out.gguf"])
def test_an_output_name_with_a_suffix_we_do_not_write_is_refused(trio: tuple[Path, Path, Path], tmp_path: Path,
                                                                  name: str) -> None:
    assert_user_error(cli(*merge_args(trio, tmp_path / name)), name, ".safetensors")
    assert not (tmp_path / name).exists() and temp_leftovers(tmp_path) == []


def test_the_python_api_follows_the_rule(trio: tuple[Path, Path, Path], tmp_path: Path) -> None:
    base, plan, pred = trio
    models = tmp_path / "models"
    before = users_folder(models)
    with pytest.raises(OutputError, match=r"my_finetune_A\.safetensors"):
        merge("task_arithmetic", base, [plan, pred]).save(models)
    with pytest.raises(OutputError, match="did not write"):
        save_file({"w": torch.ones(1)}, models / "my_finetune_A.safetensors")
    assert sha256_of([models]) == before
    with pytest.warns(UserWarning, match="moved it to"):
        merge("task_arithmetic", base, [plan, pred]).save(models, overwrite=True)
    with open_checkpoint(models) as ckpt:
        assert ckpt.keys() == sorted(["head.w", "layers.0.w", "layers.1.w", "layers.2.w"])


def test_an_empty_existing_folder_is_used(trio: tuple[Path, Path, Path], tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    assert cli(*merge_args(trio, tmp_path / "empty")).exit_code == 0
    assert (tmp_path / "empty" / "model.safetensors").is_file()
