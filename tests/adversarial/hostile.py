"""Builders of hostile and broken checkpoint files for the reading tests, and the three-command check.

Every builder writes bytes directly (no validation), so a test states exactly what is on disk.
:func:`assert_refused_everywhere` runs ``inspect``, ``analyze`` and ``merge`` on one bad input and
checks the contract of ``contract.py`` for each.
"""

from __future__ import annotations

import json
import os
import pickle
import struct
import zipfile
from dataclasses import dataclass
from pathlib import Path

import torch

from mergekit_dpt.io import save_file
from tests.adversarial.contract import Outcome, assert_nothing_written, assert_user_error, cli, sha256_of

NAMES = ("layers.0.w", "layers.1.w", "head.b")


def entry(dtype: str, shape: list[int], begin: int, end: int) -> dict[str, object]:
    return {"dtype": dtype, "shape": shape, "data_offsets": [begin, end]}


def raw_safetensors(path: Path, header: dict[str, object] | bytes, data: bytes = b"",
                    length: int | None = None) -> Path:
    """``length`` (default: the JSON's) as the 8-byte prefix, the header JSON (or raw bytes), then ``data``."""
    blob = header if isinstance(header, bytes) else json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(blob) if length is None else length) + blob + data)
    return path


def model_tensors(seed: int) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return {"layers.0.w": torch.randn(4, 4, generator=gen), "layers.1.w": torch.randn(4, generator=gen),
            "head.b": torch.randn(3, generator=gen)}


def valid_file(path: Path, seed: int = 0) -> Path:
    """A small valid safetensors file holding :data:`NAMES` (float32)."""
    save_file(model_tensors(seed), path)
    return path


@dataclass(frozen=True)
class Good:
    """Valid inputs next to the bad one: a base and a second fine-tuned model."""

    base: Path
    other: Path


def good_inputs(folder: Path) -> Good:
    folder.mkdir(parents=True, exist_ok=True)
    return Good(valid_file(folder / "base.safetensors", 0), valid_file(folder / "other.safetensors", 2))


def zero_tensor_header(path: Path, count: int) -> Path:
    """A header of ``count`` zero-size F32 tensors ``h.<i>.w`` (one auto layer group each), no data."""
    body = b",".join(b'"h.%d.w":{"dtype":"F32","shape":[0],"data_offsets":[0,0]}' % i for i in range(count))
    blob = b"{" + body + b"}"
    return raw_safetensors(path, blob + b" " * (-len(blob) % 8))


def deep_header(path: Path, depth: int) -> Path:
    """``{"a": [[[...]]]}`` nested ``depth`` deep inside a valid length prefix."""
    return raw_safetensors(path, b'{"a": ' + b"[" * depth + b"]" * depth + b"}")


class Reduce:
    """A pickled object whose unpickling would run ``os.system`` (it never may)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return os.system, (f"touch {self.marker}",)


def torch_zip_with_pickle(path: Path, pickle_bytes: bytes) -> Path:
    """A valid ``torch.save`` zip archive whose ``archive/data.pkl`` is replaced by ``pickle_bytes``."""
    source = path.with_name(path.name + ".src")
    torch.save({"w": torch.ones(3)}, source)
    with zipfile.ZipFile(source) as archive, zipfile.ZipFile(path, "w") as out:
        for name in archive.namelist():
            out.writestr(name, pickle_bytes if name.endswith("/data.pkl") else archive.read(name))
    source.unlink()
    return path


def random_bytes(size: int, seed: int = 0) -> bytes:
    gen = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (size,), generator=gen, dtype=torch.uint8).numpy().tobytes()


def legacy_pt(path: Path, obj: object) -> Path:
    torch.save(obj, path, _use_new_zipfile_serialization=False)
    return path


def plain_pickle(path: Path, obj: object) -> Path:
    path.write_bytes(pickle.dumps(obj, protocol=2))
    return path


def run_commands(bad: Path, good: Good, out: Path) -> dict[str, Outcome]:
    """``inspect``, ``analyze`` and ``merge`` with ``bad`` as a fine-tuned input."""
    return {
        "inspect": cli("inspect", bad),
        "analyze": cli("analyze", "--base", good.base, bad, good.other, "--k", "10", "-q"),
        "merge": cli("merge", "--method", "task_arithmetic", "--base", good.base, bad, "-o", out, "-q"),
    }


def assert_refused_everywhere(bad: Path, good: Good, tmp: Path, *names: object) -> dict[str, str]:
    """Each command exits 1 with one ``Error:`` line naming ``names`` (default: ``bad``); nothing is
    written at the merge target or beside it; the inputs are unchanged. Returns the error lines."""
    watched = [p for p in (bad, good.base, good.other) if p.is_file() or p.is_dir()]
    before = sha256_of(watched)
    out = tmp / "merged" / "out.safetensors"
    out.parent.mkdir(exist_ok=True)
    lines = {}
    for command, outcome in run_commands(bad, good, out).items():
        try:
            lines[command] = assert_user_error(outcome, *(names or (bad,)))
        except AssertionError as exc:
            raise AssertionError(f"dptmerge {command}: {exc}") from None
    assert_nothing_written(out)
    assert sha256_of(watched) == before
    return lines
