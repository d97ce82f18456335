"""Small valid motion data sets on disk (ETH/UCY text, JRDB/JTA ndjson) for the hostile-input tests to spoil.

Every builder writes the least data that still gives samples in every split, so a run on it is quick
and a failure on a spoiled copy is plainly the spoiled file's fault.
"""

from __future__ import annotations

import json
import os
import signal
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

Row = tuple[float, float, float, float]
HELD_OUT, TRAINING = "biwi_hotel", "crowds_zara01"  # the hotel fold: test = biwi_hotel, train/val = zara01
STEP = 6  # ndjson frames per annotation step


def walkers(n_frames: int = 30, step: int = 10, speed: float = 0.4) -> list[Row]:
    """Two pedestrians walking side by side (egos, ``speed`` m per step) and one standing 5 m away."""
    rows: list[Row] = []
    for k in range(n_frames):
        rows += [(k * step, 1, speed * k, 0.0), (k * step, 2, speed * k, 1.0), (k * step, 3, 5.0, 5.0)]
    return rows


def scene_text(rows: list[Row]) -> str:
    return "".join(f"{f}\t{p}\t{x}\t{y}\n" for f, p, x, y in rows)


def eth_ucy_root(root: Path) -> Path:
    """all_data/, train/, val/ of two scenes (20 samples per file), for ``--fold hotel``."""
    for folder in ("all_data", "train", "val"):
        (root / folder).mkdir(parents=True, exist_ok=True)
    for scene in (HELD_OUT, TRAINING):
        for path in (root / "all_data" / f"{scene}.txt", root / "train" / f"{scene}_train.txt",
                     root / "val" / f"{scene}_val.txt"):
            path.write_text(scene_text(walkers()))
    return root


def train_file(root: Path) -> Path:
    """The one training file of the hotel fold (spoil it to spoil the training split)."""
    return root / "train" / f"{TRAINING}_train.txt"


def track(f: int, p: int, x: float, y: float, jta: bool = False) -> dict[str, Any]:
    t: dict[str, Any] = {"f": f, "p": p, "x": x, "y": y, "h": 1.7, "w": 0.5, "l": 0.4, "rot_z": 0.1,
                         "bb_left": 100.0 * p + f, "bb_top": 50.0, "bb_width": 40.0, "bb_height": 120.0}
    if jta:
        for j in range(22):
            t |= {f"x{j}": x + 0.01 * j, f"y{j}": y, f"z{j}": 0.05 * j, f"xx{j}": 300.0 + j, f"yy{j}": 200.0 + j}
    return t


def ndjson_lines(jta: bool = False) -> list[str]:
    """One 21-frame scene: primary 1 walks along x, pedestrian 2 walks beside it (lines 2, 3 are frame 0)."""
    objs: list[dict[str, Any]] = [{"scene": {"id": 0, "p": 1, "s": 0, "e": 20 * STEP, "fps": 2.5}}]
    for k in range(21):
        objs += [{"track": track(k * STEP, 1, 0.4 * k, 0.0, jta)}, {"track": track(k * STEP, 2, 0.4 * k, 1.0, jta)}]
    return [json.dumps(o) for o in objs]


def ndjson_root(root: Path, jta: bool = False) -> Path:
    """train/, val/, test/ with one valid file each (one sample per split)."""
    for split in ("train", "val", "test"):
        (root / split).mkdir(parents=True, exist_ok=True)
        (root / split / "a.ndjson").write_text("\n".join(ndjson_lines(jta)) + "\n")
    return root


def edit_track(lines: list[str], index: int, **changes: Any) -> list[str]:
    """``lines`` with track line ``index`` (0-based) changed; a value of ``...`` removes that field."""
    obj = json.loads(lines[index])
    for key, value in changes.items():
        if value is ...:
            obj["track"].pop(key)
        else:
            obj["track"][key] = value
    return [*lines[:index], json.dumps(obj), *lines[index + 1 :]]


@contextmanager
def no_hang(seconds: int = 30) -> Iterator[None]:
    """Fail (instead of blocking forever) if the body takes longer than ``seconds``."""

    def expire(signum: int, frame: object) -> None:
        raise AssertionError(f"still running after {seconds} s: it hangs")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def make_fifo(path: Path) -> Path:
    """A named pipe at ``path``: opening it for reading would block until someone writes."""
    path.unlink(missing_ok=True)
    os.mkfifo(path)
    return path
