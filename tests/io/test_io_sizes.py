from __future__ import annotations

import pytest

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.io import format_size, parse_size


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("500MB", 500_000_000),
        ("2GB", 2_000_000_000),
        ("2GiB", 2 * 2**30),
        ("500MiB", 500 * 2**20),
        ("1024", 1024),
        ("  3 kb ", 3000),
        ("1.5GB", 1_500_000_000),
        ("7b", 7),
        ("1TiB", 2**40),
        (4096, 4096),
    ],
)
def test_parse_size(text: str | int, expected: int) -> None:
    assert parse_size(text) == expected


@pytest.mark.parametrize("text", ["", "MB", "5 XB", "-1MB", "0", "1.5", "1e9", "2 G B", "abc"])
def test_parse_size_rejects(text: str) -> None:
    with pytest.raises(ParameterError):
        parse_size(text)


@pytest.mark.parametrize("value", [0, -5, True, 2.5, None])
def test_parse_size_rejects_non_sizes(value: object) -> None:
    with pytest.raises(ParameterError):
        parse_size(value)  # type: ignore[arg-type]


def test_format_size() -> None:
    assert format_size(999) == "999 B"
    assert format_size(1_500_000_000) == "1.5 GB"
