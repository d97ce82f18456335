"""The provenance record's creation time: SOURCE_DATE_EPOCH fixes it for every kind of output."""

from __future__ import annotations

import json

import pytest

from mergekit_dpt.provenance import METADATA_KEY, provenance


@pytest.mark.parametrize("kind", ["merge", "task_vector", "material", "mask", "lora_adapter"])
def test_source_date_epoch_fixes_the_creation_time(kind: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    assert json.loads(provenance(kind)[METADATA_KEY])["created"] == "2023-11-14T22:13:20Z"


def test_without_it_the_time_is_now(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("SOURCE_DATE_EPOCH", raising=False)
    assert json.loads(provenance("merge")[METADATA_KEY])["created"] != "2023-11-14T22:13:20Z"
