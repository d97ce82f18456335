"""What a DPT run produces: the step log, the saved materials and masks (metadata, formats), the
summary, and that the analysis reads the materials directly."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from mergekit_dpt.analysis import analyze
from mergekit_dpt.dpt import DPTTrainer, load_mask_file, read_log
from mergekit_dpt.groups import GROUPS_METADATA_KEY, GroupRules
from mergekit_dpt.io import open_checkpoint
from mergekit_dpt.provenance import read_provenance
from tests.dpt.dpthelpers import TASKS2, TinyNet, make_batches

GROUPS = ["first=^trunk\\.0\\.", "second=^trunk\\.3\\."]


def _run(tmp_path: Path, **kwargs: object) -> tuple[DPTTrainer, object]:
    trainer = DPTTrainer(TinyNet(), TASKS2, scope=r"^trunk\.", groups=GROUPS, progress=False,
                         log_path=tmp_path / "live.jsonl", **kwargs)  # type: ignore[arg-type]
    return trainer, trainer.fit(make_batches(), epochs=4)


def test_log_records_mask_evolution_per_group(tmp_path: Path) -> None:
    trainer, result = _run(tmp_path)
    log = result.log  # type: ignore[attr-defined]
    assert [r["step"] for r in log] == list(range(1, 17))
    growth = [r for r in log if r["phase"] == "growth"]
    assert len(growth) == 8 and all("groups" not in r for r in log if r["phase"] == "frozen")
    for record in growth:
        for task in "ab":
            assert set(record["groups"][task]) == {"first", "second"}
            assert sum(record["groups"][task].values()) == record["size"][task]
            assert set(record["loss"]) == {"a", "b"}
    assert sum(r["new"]["a"] for r in log) == trainer.masks.size("a")
    assert read_log(tmp_path / "live.jsonl") == log


def test_log_every_keeps_growth_end_and_last_step(tmp_path: Path) -> None:
    _, result = _run(tmp_path, log_every=5)
    assert [r["step"] for r in result.log] == [5, 8, 10, 15, 16]  # type: ignore[attr-defined]


def test_save_writes_materials_masks_record_and_log(tmp_path: Path) -> None:
    trainer, result = _run(tmp_path)
    paths = result.save(tmp_path / "out")  # type: ignore[attr-defined]
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        ".mergekit_dpt-files.json",  # the ledger of the non-checkpoint files we wrote (io.owned_files)
        "a.mask.safetensors", "a.safetensors", "b.mask.safetensors", "b.safetensors", "base.safetensors",
        "log.jsonl", "run.json",
    ]
    result.save(tmp_path / "out")  # type: ignore[attr-defined]  # our own files: replaced without a flag
    with open_checkpoint(paths["a"]) as ckpt:
        record = read_provenance(ckpt.metadata())
        assert record is not None and record["kind"] == "material" and record["task"] == "a"
        assert GroupRules.from_metadata(ckpt.metadata()) is not None
        assert json.loads(ckpt.metadata()[GROUPS_METADATA_KEY])[0] == ["first", "^trunk\\.0\\."]
        assert set(ckpt.keys()) == set(TinyNet().state_dict())
    with open_checkpoint(paths["a.mask"]) as ckpt:
        record = read_provenance(ckpt.metadata())
        assert record is not None and record["kind"] == "mask" and record["complete"] is True
        assert record["scope_count"] == record["budget"] == trainer.masks.size("a")
        assert record["scope_size"] == trainer.masks.scope_size
        assert record["outside"] == ["head_a.bias", "head_a.weight"]  # task a's own head (policy "own")
        assert record["count"] == record["budget"] + 13
    mask = load_mask_file(paths["a.mask"])
    assert set(mask) == {*trainer.plan.scoped, "head_a.weight", "head_a.bias"}
    assert all(m.dtype == torch.bool for m in mask.values()) and bool(mask["head_a.weight"].all())
    run = json.loads(paths["run"].read_text())
    assert run["config"]["allocation"] == {"a": "1/2", "b": "1/2"} and run["files"]["a"] == "a.safetensors"
    assert read_log(paths["log"]) == result.log  # type: ignore[attr-defined]


def test_analysis_of_materials_finds_no_overlap(tmp_path: Path) -> None:
    _, result = _run(tmp_path, allocation={"a": 0.4, "b": 0.4})
    paths = result.save(tmp_path / "out")  # type: ignore[attr-defined]
    report = analyze(paths["base"], [paths["a"], paths["b"]], k=(1, 10, 25), include=r"^trunk\.")
    assert report.group_source == "metadata"
    assert all(r.conflict == 0 for r in report.results)


def test_summary_and_task_vector(tmp_path: Path) -> None:
    _, result = _run(tmp_path)
    text = result.summary()  # type: ignore[attr-defined]
    assert "2 tasks" in text and "a: owns" in text and "a&b 0" in text
    tau = result.task_vector("a")  # type: ignore[attr-defined]
    mask = result.masks["a"]  # type: ignore[attr-defined]
    assert all(bool((tau[n][~m] == 0).all()) for n, m in mask.items())


def test_tied_weights_get_a_mask_under_every_name(tmp_path: Path) -> None:
    model = TinyNet()
    model.tied = model.trunk[3]  # the same Linear under a second name
    trainer = DPTTrainer(model, TASKS2, scope=r"^trunk\.", progress=False)
    result = trainer.fit(make_batches(), epochs=1)
    assert "tied.weight" not in trainer.plan.scoped
    saved = load_mask_file(result.save(tmp_path / "out")["a.mask"])
    assert torch.equal(saved["tied.weight"], saved["trunk.3.weight"])


@pytest.mark.parametrize("outside", ["own", "shared", "freeze"])
def test_sparse_merge_engine_uses_materials_and_mask_files(tmp_path: Path, outside: str) -> None:
    from mergekit_dpt.merge import merge

    trainer = DPTTrainer(TinyNet(), TASKS2, scope=r"^trunk\.", allocation={"a": 0.4, "b": 0.4}, outside=outside,
                         progress=False)
    result = trainer.fit(make_batches(), epochs=2)
    paths = result.save(tmp_path)
    merged = merge("sparse", paths["base"], [paths["a"], paths["b"]], k=100).to_dict()  # masks found beside
    tau_a, tau_b = result.task_vector("a"), result.task_vector("b")
    for name, base in result.base.items():
        shared_once = outside == "shared" and not name.startswith("trunk.")  # identical in both materials
        expected = base + tau_a[name] if shared_once else base + tau_a[name] + tau_b[name]
        assert torch.allclose(merged[name], expected, atol=1e-6), name
