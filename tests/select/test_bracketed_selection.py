"""Global top-K statistics read checkpoint files in one sampled pass; the merge is unchanged by it."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mergekit_dpt.merge import merge
from mergekit_dpt.select import bracket
from tests.helpers import perturb, random_model, write

SHAPES = {f"layers.{i}.w": (128, 96) for i in range(6)} | {"embed.weight": (300, 32), "norm.weight": (96,)}


@pytest.mark.parametrize(("method", "params"), [("sparse", {"k": 1}), ("sparse", {"k": 5, "overlap": "mean"}),
                                                ("localize_stitch", {"k": 2}), ("ties", {"k": 10})])
def test_sampled_selection_gives_the_same_merge(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                method: str, params: dict) -> None:
    base = random_model(0, SHAPES)
    paths = [write(tmp_path / "base.safetensors", base)]
    for seed in (1, 2):
        paths.append(write(tmp_path / f"ft{seed}.safetensors", perturb(base, seed)))
    plain = merge(method, paths[0], paths[1:], **params).to_dict()
    calls: list[int] = []
    original = bracket.bracket_ranks

    def spy(*args, **kwargs):
        found = original(*args, **kwargs)
        calls.append(len(found))
        return found

    monkeypatch.setattr(bracket, "SAMPLE_TARGET", 1024)
    monkeypatch.setattr(bracket, "MIN_STEP", 4)
    monkeypatch.setattr("mergekit_dpt.select.radix.bracket_ranks", spy)
    sampled = merge(method, paths[0], paths[1:], **params).to_dict()
    assert calls and calls[0] == 2  # both tasks' thresholds came from the one-pass bracket
    assert all(torch.equal(plain[k], sampled[k]) for k in plain)
