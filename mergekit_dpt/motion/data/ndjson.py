"""Readers for Social-Transmotion's preprocessed JRDB (``jrdb_2dbox``) and JTA (``jta_all_visual_cues``).

Both are TrajNet++-style ndjson files, one JSON object per line:
``{"scene": {"id", "p", "s", "e", "fps", ...}}`` (primary pedestrian ``p`` from frame ``s`` to ``e``) and
``{"track": {"f", "p", "x", "y", "h", "w", "l", "rot_z", "bb_left", "bb_top", "bb_width", "bb_height",
...}}``; JTA tracks add 3D joints ``x0..x21, y0..y21, z0..z21`` and 2D joints ``xx0..xx21, yy0..yy21``.
A scene's frames are the primary's frames in ``[s, e]``; it must have 21 of them. The primary is the
ego (slot 0); neighbours follow the shared rule (present at every observed step, within 6 m while
observed, nearest first). Cues are per-agent displacements from the agent's own value at the last
observed step, as in Social-Transmotion; JRDB boxes are also scaled by 0.25. Layout on disk:
``PATH/{train,val,test}/*.ndjson``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mergekit_dpt.errors import DataError
from mergekit_dpt.motion.data.samples import OBS_LEN, SEQ_LEN, MotionSamples, centre, concat, select_neighbours

N_JOINTS = 22
BOX2D = ("bb_left", "bb_top", "bb_width", "bb_height")
BOX3D = ("h", "w", "l", "rot_z")
POSE3D = tuple(tuple(f"{c}{j}" for c in "xyz") for j in range(N_JOINTS))
POSE2D = tuple((f"xx{j}", f"yy{j}") for j in range(N_JOINTS))


@dataclass(frozen=True)
class CueField:
    name: str  # the model's cue name
    keys: tuple[tuple[str, ...], ...]  # per token (one for a box, one per joint for a pose): its fields
    scale: float = 1.0


FORMATS: dict[str, tuple[CueField, ...]] = {
    "jrdb": (CueField("box2d", (BOX2D,), 0.25),),
    "jta": (CueField("box3d", (BOX3D,)), CueField("box2d", (BOX2D,)), CueField("pose3d", POSE3D),
            CueField("pose2d", POSE2D)),
}


def format_cues(kind: str) -> tuple[str, ...]:
    return tuple(c.name for c in FORMATS[kind])


def read_ndjson(path: Path) -> tuple[list[dict[str, Any]], dict[tuple[int, int], dict[str, Any]]]:
    """The scenes and the tracks (keyed by (frame, pedestrian)) of one ndjson file."""
    scenes: list[dict[str, Any]] = []
    tracks: dict[tuple[int, int], dict[str, Any]] = {}
    with open(path, encoding="utf-8") as fh:
        for n, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
                if "scene" in obj:
                    sc = obj["scene"]
                    scenes.append({"p": int(sc["p"]), "s": int(sc["s"]), "e": int(sc["e"])})
                elif "track" in obj:
                    tr = obj["track"]
                    tracks[(int(tr["f"]), int(tr["p"]))] = tr
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
                raise DataError(f"{path}:{n}: expected a 'scene' or 'track' object ({exc})") from exc
    return scenes, tracks


def file_samples(path: Path, kind: str, scene_offset: int = 0, radius: float = 6.0, max_neighbours: int = 16
                 ) -> tuple[MotionSamples, int]:
    """The samples of one file and how many scenes were skipped (not 21 frames of the primary)."""
    scenes, tracks = read_ndjson(path)
    by_frame: dict[int, list[int]] = {}
    for f, p in tracks:
        by_frame.setdefault(f, []).append(p)
    cues = FORMATS[kind]
    A = 1 + max_neighbours
    out, skipped = [], 0
    for k, sc in enumerate(scenes):
        frames = sorted(f for f in by_frame if sc["s"] <= f <= sc["e"] and (f, sc["p"]) in tracks)
        if len(frames) != SEQ_LEN:
            skipped += 1
            continue
        peds = [sc["p"], *sorted({p for f in frames for p in by_frame[f]} - {sc["p"]})]
        window = np.array([[_fields(tracks.get((f, p)), ("x", "y")) for p in peds] for f in frames])  # (T, M, 2)
        agents = select_neighbours(window, 0, radius, max_neighbours)
        traj, valid, origin = centre(window, agents, A)
        sample_cues = {c.name: _cue(tracks, frames, [peds[a] for a in agents], c, A) for c in cues}
        out.append((traj, valid, origin, (scene_offset + k, frames[0], sc["p"]), sample_cues))
    if not out:
        return _empty(cues, A), skipped
    return MotionSamples(
        np.stack([o[0] for o in out]),
        np.stack([o[1] for o in out]),
        np.stack([o[2] for o in out]),
        np.array([o[3] for o in out], dtype=np.int64),
        {c.name: np.stack([o[4][c.name][0] for o in out]) for c in cues},
        {c.name: np.stack([o[4][c.name][1] for o in out]) for c in cues},
    ), skipped


def _fields(track: dict[str, Any] | None, keys: tuple[str, ...]) -> list[float]:
    if track is None:
        return [np.nan] * len(keys)
    return [float(track[k]) if track.get(k) is not None else np.nan for k in keys]


def _cue(tracks: dict[tuple[int, int], dict[str, Any]], frames: list[int], peds: list[int], cue: CueField,
         A: int) -> tuple[np.ndarray, np.ndarray]:
    """Values (A, To, [J,] c) as displacements from each agent's last observed value, and validity."""
    raw = np.array(
        [[[_fields(tracks.get((f, p)), keys) for keys in cue.keys] for f in frames[:OBS_LEN]] for p in peds]
    )  # (k, To, J, c)
    ok = ~np.isnan(raw).any(axis=-1) & ~np.isnan(raw[:, -1:]).any(axis=-1)  # (k, To, J)
    disp = np.where(ok[..., None], (raw - raw[:, -1:]) * cue.scale, 0.0).astype(np.float32)
    values = np.zeros((A, *disp.shape[1:]), np.float32)
    valid = np.zeros((A, *ok.shape[1:]), bool)
    values[: len(peds)], valid[: len(peds)] = disp, ok
    if len(cue.keys) == 1:  # a box: one token per step
        return values[:, :, 0], valid[:, :, 0]
    return values, valid


def _empty(cues: tuple[CueField, ...], A: int) -> MotionSamples:
    shape = {c.name: ((N_JOINTS,) if len(c.keys) > 1 else ()) for c in cues}
    return MotionSamples(
        np.zeros((0, A, SEQ_LEN, 2), np.float32), np.zeros((0, A, SEQ_LEN), bool), np.zeros((0, 2)),
        np.zeros((0, 3), np.int64),
        {c.name: np.zeros((0, A, OBS_LEN, *shape[c.name], len(c.keys[0])), np.float32) for c in cues},
        {c.name: np.zeros((0, A, OBS_LEN, *shape[c.name]), bool) for c in cues},
    )


def split_files(root: Path, split: str) -> list[Path]:
    folder = root / split
    files = sorted(folder.glob("*.ndjson")) if folder.is_dir() else []
    if not files:
        raise DataError(
            f"{folder}: no *.ndjson files; expected PATH/train, PATH/val and PATH/test folders of "
            "Social-Transmotion's preprocessed ndjson (e.g. data/jrdb_2dbox or data/jta_all_visual_cues)"
        )
    return files


def load_split(root: Path, split: str, kind: str, radius: float = 6.0, max_neighbours: int = 16) -> MotionSamples:
    parts, offset, skipped = [], 0, 0
    for path in split_files(root, split):
        part, skip = file_samples(path, kind, offset, radius, max_neighbours)
        parts.append(part)
        offset, skipped = offset + len(part) + skip, skipped + skip
    samples = concat(parts)
    if len(samples) == 0:
        raise DataError(f"{root / split}: no scene with 21 frames of its primary pedestrian ({skipped} skipped)")
    return samples
