"""ETH/UCY pedestrian data in the 4-column layout (frame, pedestrian, x, y), as DPT samples.

Sample rules (reference notes, motion-model.md §4): a window is 21 consecutive annotation steps
with no gap; the ego is any pedestrian present at all 21 steps whose path is at least 1 m long
(each becomes the ego in turn); neighbours are present at all 9 observed steps and come within 6 m
of the ego during them; the 16 nearest at the last observed step are kept; coordinates are centred
on the ego's last observed position. Leave-one-scene-out folds: test = ``all_data/<scene>.txt`` of
the held-out scene(s), train / val = ``train/`` / ``val/`` files of every other scene.

The ETH scene of the common layout is really sampled at about 0.667 s per step. By default
(``eth_source="2p5fps"``) the true 0.4 s file ``eth_2p5fps/biwi_eth_2p5fps.txt`` replaces it: whole
as the eth fold's test set, and split in time (first 80% of its frames train, last 20% val) when
ETH is a training scene. ``eth_source="sgan"`` uses the common files unchanged.
"""

from __future__ import annotations

import io
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mergekit_dpt.errors import DataError
from mergekit_dpt.motion.data.files import read_text, require_file
from mergekit_dpt.motion.data.samples import (
    OBS_LEN,
    SEQ_LEN,
    MotionSamples,
    centre,
    concat,
    select_neighbours,
)

FOLDS: dict[str, tuple[str, ...]] = {
    "eth": ("biwi_eth",),
    "hotel": ("biwi_hotel",),
    "univ": ("students001", "students003"),
    "zara1": ("crowds_zara01",),
    "zara2": ("crowds_zara02",),
}
ETH_2P5FPS = "eth_2p5fps/biwi_eth_2p5fps.txt"
ETH_SOURCES = ("2p5fps", "sgan")
TRAIN_FRACTION = 0.8  # of the 2.5 fps ETH file's frames, when it is a training scene
SCENE_FILE = "a text file of 4 numbers per line: frame pedestrian x y"


@dataclass(frozen=True)
class SceneSource:
    """One scene file, or the part of it between two fractions of its frames."""

    name: str
    path: Path
    lo: float = 0.0
    hi: float = 1.0


def read_scene(path: Path) -> np.ndarray:
    """Rows (frame, pedestrian, x, y) of a 4-column text file, as float64 (n, 4), in file order.

    Refused, naming the file and line: anything but four numbers on a line, a non-integer frame or
    pedestrian id, a NaN or infinite coordinate (the published files hold none), the same
    (frame, pedestrian) twice, and a file without rows. ``#`` starts a comment.
    """
    text = read_text(path, SCENE_FILE)
    rows = _fast_rows(text)
    if rows is None:  # some line is not 4 numbers: find it (slowly, on this error path only)
        for n, line in _data_lines(text):
            _row(path, n, line)
        raise DataError(f"{path}: cannot read it as rows of 4 numbers; expected {SCENE_FILE}")
    if len(rows) == 0:
        raise DataError(f"{path} holds no rows; expected {SCENE_FILE}")
    ids = rows[:, :2]
    bad = ~np.isfinite(rows).all(axis=1) | (ids != np.round(ids)).any(axis=1)
    if bad.any():
        n, line = _data_lines(text)[int(np.argmax(bad))]
        _row(path, n, line)
    _check_unique(path, rows, text)
    return rows


def _fast_rows(text: str) -> np.ndarray | None:
    """numpy's parse of the text, or None if some line is not 4 numbers."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": the caller says so
            rows = np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2, comments="#")
    except ValueError:
        return None
    if rows.size == 0:
        return np.zeros((0, 4))
    return rows if rows.shape[1] == 4 else None


def _data_lines(text: str) -> list[tuple[int, str]]:
    """(1-based line number, text) of every line holding data (comments stripped, blanks skipped)."""
    out = []
    for n, raw in enumerate(text.split("\n"), 1):
        line = raw.split("#", 1)[0].strip()
        if line:
            out.append((n, line))
    return out


def _row(path: Path, n: int, line: str) -> list[float]:
    """The 4 values of one line; DataError naming the line if they are not 4 finite numbers with whole ids."""
    tokens = line.split()
    if len(tokens) != 4:
        raise DataError(f"{path}:{n}: {len(tokens)} column(s) {_clip(line)!r}; expected {SCENE_FILE}")
    try:
        values = [float(t) for t in tokens]
    except ValueError:
        bad = next(t for t in tokens if not _is_float(t))
        raise DataError(f"{path}:{n}: {_clip(bad)!r} is not a number; expected {SCENE_FILE}") from None
    for name, v in zip(("frame", "pedestrian id", "x", "y"), values):
        if not math.isfinite(v):
            raise DataError(f"{path}:{n}: {name} is {v}; ETH/UCY rows hold finite values only (the published "
                            "files have no missing positions): fix or drop the row")
    for name, v in zip(("frame", "pedestrian id"), values[:2]):
        if v != round(v):
            raise DataError(f"{path}:{n}: {name} {v} is not a whole number; expected {SCENE_FILE}")
    return values


def _check_unique(path: Path, rows: np.ndarray, text: str) -> None:
    """DataError naming both lines if a (frame, pedestrian) pair appears twice."""
    _, first, counts = np.unique(rows[:, :2], axis=0, return_index=True, return_counts=True)
    if (counts == 1).all():
        return
    i = int(first[np.argmax(counts > 1)])
    same = np.flatnonzero((rows[:, 0] == rows[i, 0]) & (rows[:, 1] == rows[i, 1]))
    lines = [n for n, _ in _data_lines(text)]
    raise DataError(
        f"{path}: lines {lines[same[0]]} and {lines[same[1]]} both place pedestrian {int(rows[i, 1])} at frame "
        f"{int(rows[i, 0])}; each (frame, pedestrian) pair must appear once: drop the duplicate"
    )


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _clip(text: str, limit: int = 60) -> str:
    return text if len(text) <= limit else text[:limit] + "..."


def scene_samples(
    rows: np.ndarray,
    scene: int = 0,
    *,
    stride: int = 1,
    radius: float = 6.0,
    max_neighbours: int = 16,
    min_path: float = 1.0,
    lo: float = 0.0,
    hi: float = 1.0,
) -> MotionSamples:
    """Every (window, ego) sample of one scene; windows start every ``stride`` steps."""
    frames = np.unique(rows[:, 0])
    frames = frames[round(lo * len(frames)) : round(hi * len(frames))]
    rows = rows[np.isin(rows[:, 0], frames)]
    A = 1 + max_neighbours
    if len(frames) < SEQ_LEN:
        return _empty(A)
    step = _mode(np.diff(frames))
    peds, pidx = np.unique(rows[:, 1], return_inverse=True)
    grid = np.full((len(frames), len(peds), 2), np.nan)  # (F, P, 2), NaN = absent
    grid[np.searchsorted(frames, rows[:, 0]), pidx] = rows[:, 2:]
    gap_free = np.concatenate([[0], np.cumsum(np.diff(frames) == step)])  # steps without a gap so far
    starts = np.flatnonzero(gap_free[SEQ_LEN - 1 :] - gap_free[: len(frames) - SEQ_LEN + 1] == SEQ_LEN - 1)
    starts = starts[starts % stride == 0]
    out: list[tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int, int]]] = []
    for i in starts:
        window = grid[i : i + SEQ_LEN]  # (T, P, 2)
        cols = np.flatnonzero(~np.isnan(window[:OBS_LEN]).any(axis=(0, 2)))  # present while observed
        window = window[:, cols]
        full = ~np.isnan(window).any(axis=(0, 2))
        length = np.linalg.norm(np.diff(window, axis=0), axis=-1).sum(axis=0)  # NaN unless full
        for ego in np.flatnonzero(full & (np.nan_to_num(length) >= min_path)):
            agents = select_neighbours(window, int(ego), radius, max_neighbours)
            traj, valid, origin = centre(window, agents, A)
            out.append((traj, valid, origin, (scene, int(frames[i]), int(peds[cols[ego]]))))
    if not out:
        return _empty(A)
    return MotionSamples(
        np.stack([o[0] for o in out]),
        np.stack([o[1] for o in out]),
        np.stack([o[2] for o in out]),
        np.array([o[3] for o in out], dtype=np.int64),
    )


def _mode(values: np.ndarray) -> float:
    u, c = np.unique(values, return_counts=True)
    return float(u[np.argmax(c)])


def _empty(A: int) -> MotionSamples:
    return MotionSamples(
        np.zeros((0, A, SEQ_LEN, 2), np.float32),
        np.zeros((0, A, SEQ_LEN), bool),
        np.zeros((0, 2)),
        np.zeros((0, 3), np.int64),
    )


def available_scenes(root: Path) -> list[str]:
    folder = root / "all_data"
    if not folder.is_dir():
        raise DataError(
            f"{root}: no 'all_data' folder; expected the ETH/UCY layout all_data/, train/, val/ "
            "with <scene>.txt, <scene>_train.txt, <scene>_val.txt (see the data README)"
        )
    return sorted(p.stem for p in folder.glob("*.txt"))


def fold_sources(root: Path, fold: str, eth_source: str = "2p5fps") -> dict[str, list[SceneSource]]:
    """The scene files of each split of a leave-one-scene-out fold (a fold name or a scene name)."""
    if eth_source not in ETH_SOURCES:
        raise DataError(f"eth_source must be one of {ETH_SOURCES}, got {eth_source!r}")
    scenes = available_scenes(root)
    held = FOLDS.get(fold, (fold,) if fold in scenes else None)
    if held is None:
        raise DataError(f"unknown fold {fold!r}; choose one of {sorted(FOLDS)} or a scene of {root}: {scenes}")
    missing = [s for s in held if s not in scenes]
    if missing:
        raise DataError(f"fold {fold!r} needs {missing} under {root / 'all_data'}; found {scenes}")
    eth_file = root / ETH_2P5FPS
    if eth_source == "2p5fps" and "biwi_eth" in scenes and not eth_file.is_file():
        raise DataError(f"{eth_file} not found; pass eth_source='sgan' to use all_data/biwi_eth.txt")
    use_2p5 = eth_source == "2p5fps"
    test = [SceneSource(s, eth_file if use_2p5 and s == "biwi_eth" else root / "all_data" / f"{s}.txt") for s in held]
    train, val = [], []
    for s in scenes:
        if s in held:
            continue
        if use_2p5 and s == "biwi_eth":
            train.append(SceneSource(s, eth_file, 0.0, TRAIN_FRACTION))
            val.append(SceneSource(s, eth_file, TRAIN_FRACTION, 1.0))
            continue
        train.append(SceneSource(s, root / "train" / f"{s}_train.txt"))
        val.append(SceneSource(s, root / "val" / f"{s}_val.txt"))
    for src in train + val + test:
        require_file(src.path, f"{SCENE_FILE} (scene {src.name!r} of fold {fold!r})")
    return {"train": train, "val": val, "test": test}


def load_split(
    sources: list[SceneSource], *, stride: int = 1, radius: float = 6.0, max_neighbours: int = 16
) -> MotionSamples:
    """The samples of every scene file of one split; DataError naming a file no sample can be cut from."""
    parts = []
    for k, src in enumerate(sources):
        rows = read_scene(src.path)
        part = scene_samples(rows, k, stride=stride, radius=radius, max_neighbours=max_neighbours, lo=src.lo, hi=src.hi)
        if len(part) == 0 and (stride == 1 or len(scene_samples(rows, k, lo=src.lo, hi=src.hi)) == 0):
            raise DataError(f"{_describe(src)}: no sample can be cut from it: {_why_empty(rows, src)}")
        parts.append(part)
    return concat(parts)


def _describe(src: SceneSource) -> str:
    if (src.lo, src.hi) == (0.0, 1.0):
        return str(src.path)
    return f"{src.path} (frames {100 * src.lo:.0f}-{100 * src.hi:.0f}%)"


def _why_empty(rows: np.ndarray, src: SceneSource) -> str:
    """Why a scene yields no sample: its longest gap-free pedestrian track, against the 21 steps needed."""
    frames = np.unique(rows[:, 0])
    frames = frames[round(src.lo * len(frames)) : round(src.hi * len(frames))]
    step = _mode(np.diff(frames)) if len(frames) > 1 else 0.0
    longest = 0
    for ped in np.unique(rows[:, 1]):
        mine = np.sort(rows[(rows[:, 1] == ped) & np.isin(rows[:, 0], frames), 0])
        run = best = int(len(mine) > 0)
        for gap in np.diff(mine):
            run = run + 1 if gap == step else 1
            best = max(best, run)
        longest = max(longest, best)
    need = (f"a sample needs a pedestrian present at {SEQ_LEN} consecutive steps ({OBS_LEN} observed + "
            f"{SEQ_LEN - OBS_LEN} future, no frame gap) who moves at least 1 m")
    found = ("no one on a long enough track moves 1 m" if longest >= SEQ_LEN
             else f"the longest track here covers {longest} step(s) of {len(frames)} frame(s)")
    return f"{need}, but {found}; drop this scene file or give it longer tracks"
