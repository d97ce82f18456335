"""Readers for Social-Transmotion's preprocessed JRDB (``jrdb_2dbox``) and JTA (``jta_all_visual_cues``).

Both are TrajNet++-style ndjson files, one JSON object per line:
``{"scene": {"id", "p", "s", "e", "fps", ...}}`` (primary pedestrian ``p`` from frame ``s`` to ``e``) and
``{"track": {"f", "p", "x", "y", "h", "w", "l", "rot_z", "bb_left", "bb_top", "bb_width", "bb_height",
...}}``; JTA tracks add 3D joints ``x0..x21, y0..y21, z0..z21`` and 2D joints ``xx0..xx21, yy0..yy21``.
A scene's frames are the primary's frames in ``[s, e]``; it must have 21 of them. The primary is the
ego (slot 0); neighbours follow the shared rule (present at every observed step, within 6 m while
observed, nearest first). Cues are per-agent displacements from the agent's own value at the last
observed step, as in Social-Transmotion; JRDB boxes are also scaled by 0.25; a cue field that is
absent, null or NaN marks that cue missing (invalid) at that step. Layout on disk:
``PATH/{train,val,test}/*.ndjson``. A malformed line, a duplicate track or a file no sample can be
cut from is a DataError naming the file and line (:func:`read_ndjson`); nothing is skipped silently
except scenes without exactly 21 frames of their primary (counted).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mergekit_dpt.errors import DataError
from mergekit_dpt.motion.data.files import text_lines
from mergekit_dpt.motion.data.samples import OBS_LEN, SEQ_LEN, MotionSamples, centre, concat, select_neighbours

N_JOINTS = 22
BOX2D = ("bb_left", "bb_top", "bb_width", "bb_height")
BOX3D = ("h", "w", "l", "rot_z")
POSE3D = tuple(tuple(f"{c}{j}" for c in "xyz") for j in range(N_JOINTS))
POSE2D = tuple((f"xx{j}", f"yy{j}") for j in range(N_JOINTS))
NDJSON_FILE = 'TrajNet++ ndjson: one {"scene": ...} or {"track": ...} JSON object per line'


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


def read_ndjson(
    path: Path, kind: str | None = None
) -> tuple[list[dict[str, Any]], dict[tuple[int, int], dict[str, Any]]]:
    """The scenes and the tracks (keyed by (frame, pedestrian)) of one ndjson file.

    DataError naming the file, line and field for: a line that is not a JSON ``scene`` or ``track``
    object, a missing or non-integer ``p`` / ``s`` / ``e`` / ``f``, a missing or non-finite ``x`` / ``y``,
    a cue field of ``kind`` that is not a number (null or NaN mark a missing cue), an infinite cue
    value, the same (frame, pedestrian) twice, and a file without a scene.
    """
    scenes: list[dict[str, Any]] = []
    tracks: dict[tuple[int, int], dict[str, Any]] = {}
    seen: dict[tuple[int, int], int] = {}
    cue_keys = [k for c in FORMATS[kind] for keys in c.keys for k in keys] if kind else []
    for n, line in text_lines(path, NDJSON_FILE):
        where = f"{path}:{n}"
        try:
            obj = json.loads(line)
        except (json.JSONDecodeError, RecursionError) as exc:
            raise DataError(f"{where}: not JSON ({exc}); expected {NDJSON_FILE}") from None
        if not isinstance(obj, dict) or len(obj.keys() & {"scene", "track"}) != 1:
            raise DataError(f'{where}: expected one JSON object {{"scene": {{...}}}} or {{"track": {{...}}}}, '
                            f"got {_kind(obj)}")
        if "scene" in obj:
            sc = _object(obj["scene"], "scene", where)
            scenes.append({k: _integer(sc, k, "scene", where) for k in ("p", "s", "e")})
            continue
        tr = _object(obj["track"], "track", where)
        key = (_integer(tr, "f", "track", where), _integer(tr, "p", "track", where))
        for k in ("x", "y"):
            _number(tr, k, where, missing_ok=False)
        bad = [k for k in cue_keys if (v := tr.get(k)) is not None and (type(v) not in _NUMBERS or v in _INFS)]
        if bad:  # one comprehension per track: JTA tracks carry 118 cue fields
            _number(tr, bad[0], where, missing_ok=True)
        if key in seen:
            raise DataError(f"{where}: pedestrian {key[1]} at frame {key[0]} again (first on line {seen[key]}); "
                            "each (frame, pedestrian) track must appear once: drop the duplicate")
        seen[key], tracks[key] = n, tr
    if not scenes:
        found = f"only {len(tracks)} track line(s)" if tracks else "no lines at all"
        raise DataError(f"{path}: no 'scene' line ({found}); expected {NDJSON_FILE}")
    return scenes, tracks


_NUMBERS = (int, float)  # exact types: a bool is no number here
_INFS = (math.inf, -math.inf)


def _object(value: Any, name: str, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise DataError(f"{where}: {name!r} must be a JSON object, got {_kind(value)}")
    return value


def _integer(obj: dict[str, Any], key: str, name: str, where: str) -> int:
    value = obj.get(key)
    if value is None:
        raise DataError(f"{where}: the {name} has no {key!r} field; expected {NDJSON_FILE}")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (
        isinstance(value, float) and not value.is_integer()
    ):
        raise DataError(f"{where}: {name} field {key!r} must be a whole number, got {_kind(value)}")
    return int(value)


def _number(obj: dict[str, Any], key: str, where: str, missing_ok: bool) -> None:
    value = obj.get(key)
    if value is None and missing_ok:
        return
    if value is None:
        raise DataError(f"{where}: the track has no {key!r} field; every track needs finite 'x' and 'y' (metres)")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DataError(f"{where}: track field {key!r} must be a number, got {_kind(value)}")
    if math.isinf(value) or (math.isnan(value) and not missing_ok):
        raise DataError(f"{where}: track field {key!r} is {value}; 'x' and 'y' must be finite, a cue value finite "
                        "or null (missing)")


def _kind(value: Any) -> str:
    text = json.dumps(value)
    return f"{type(value).__name__} {text if len(text) <= 40 else text[:40] + '...'}"


def file_samples(path: Path, kind: str, scene_offset: int = 0, radius: float = 6.0, max_neighbours: int = 16
                 ) -> tuple[MotionSamples, int]:
    """The samples of one file and how many scenes were skipped (not 21 frames of the primary)."""
    scenes, tracks = read_ndjson(path, kind)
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
        first = scenes[0]
        have = sum((f, first["p"]) in tracks for f in by_frame if first["s"] <= f <= first["e"])
        raise DataError(
            f"{path}: none of its {len(scenes)} scene(s) can be cut into a sample: each needs exactly {SEQ_LEN} "
            f"frames of its primary pedestrian between its frames 's' and 'e' (the first scene, pedestrian "
            f"{first['p']} from frame {first['s']} to {first['e']}, has {have}); drop this file or fix its scenes"
        )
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
    parts, offset = [], 0
    for path in split_files(root, split):
        part, skip = file_samples(path, kind, offset, radius, max_neighbours)
        parts.append(part)
        offset += len(part) + skip
    return concat(parts)
