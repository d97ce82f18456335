"""Readers for Social-Transmotion's preprocessed JRDB (``jrdb_2dbox``) and JTA (``jta_all_visual_cues``).

Both are TrajNet++-style ndjson files, one JSON object per line:
``{"scene": {"id", "p", "s", "e", "fps", ...}}`` (primary pedestrian ``p`` from frame ``s`` to ``e``) and
``{"track": {"f", "p", "x", "y", "h", "w", "l", "rot_z", "bb_left", "bb_top", "bb_width", "bb_height",
...}}``; JTA tracks add 3D joints ``x0..x21, y0..y21, z0..z21`` and 2D joints ``xx0..xx21, yy0..yy21``.
A track whose ``x`` and ``y`` are both ``NaN`` says the pedestrian is not seen at that frame (JSON
``NaN``, as Python writes it). A scene's frames are the primary's frames in ``[s, e]``; how they are cut
into 21-frame windows and which agents fill the slots is the data protocol (:mod:`.protocols`). Cues
are per-agent displacements from the agent's own value at the last observed step, as in
Social-Transmotion; JRDB boxes are also scaled by 0.25; a cue field that is absent, null or NaN marks
that cue missing (invalid) at that step. Layout on disk: ``PATH/{train,val,test}/*.ndjson``. A
malformed line, a duplicate track or a file no sample can be cut from is a DataError naming the file
and line (:func:`read_ndjson`). What a build leaves out is counted in the samples' ``notes``: scenes
shorter than 21 frames, the frames after a scene's last window, windows with a frame gap (``dpt``),
and samples whose primary has no position at the last observed step (the normalisation origin).
"""

from __future__ import annotations

import bisect
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mergekit_dpt.errors import DataError
from mergekit_dpt.motion.data import protocols
from mergekit_dpt.motion.data.files import text_lines
from mergekit_dpt.motion.data.samples import OBS_LEN, SEQ_LEN, MotionSamples, add_notes, centre, concat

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
    object, a missing or non-integer ``p`` / ``s`` / ``e`` / ``f``, a missing or infinite ``x`` / ``y`` or
    only one of them NaN (both NaN: not seen at that frame),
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
        _position(tr, where)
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


def _number(obj: dict[str, Any], key: str, where: str, missing_ok: bool, nan_ok: bool = False) -> None:
    value = obj.get(key)
    if value is None and missing_ok:
        return
    if value is None:
        raise DataError(f"{where}: the track has no {key!r} field; every track needs finite 'x' and 'y' (metres)")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DataError(f"{where}: track field {key!r} must be a number, got {_kind(value)}")
    if math.isinf(value) or (math.isnan(value) and not (missing_ok or nan_ok)):
        raise DataError(f"{where}: track field {key!r} is {value}; 'x' and 'y' must be finite, a cue value finite "
                        "or null (missing)")


def _position(track: dict[str, Any], where: str) -> None:
    """DataError unless ``x`` and ``y`` are two finite numbers, or both NaN (not seen at this frame)."""
    for k in ("x", "y"):
        _number(track, k, where, missing_ok=False, nan_ok=True)
    x, y = track["x"], track["y"]
    if math.isnan(x) != math.isnan(y):
        k, v, other = ("x", x, y) if math.isnan(x) else ("y", y, x)
        raise DataError(f"{where}: track field {k!r} is {v} but the other coordinate is {other}; a position is two "
                        "finite numbers, or NaN in both 'x' and 'y' (the pedestrian is not seen at this frame)")


def _kind(value: Any) -> str:
    text = json.dumps(value)
    return f"{type(value).__name__} {text if len(text) <= 40 else text[:40] + '...'}"


def file_samples(path: Path, kind: str, scene_offset: int = 0, radius: float = 6.0, max_neighbours: int = 16,
                 protocol: str = protocols.DEFAULT_PROTOCOL) -> tuple[MotionSamples, int]:
    """The samples of one file and how many of its scenes are shorter than one window (21 primary frames).

    ``samples.notes`` counts everything the build left out (see the module docstring).
    """
    samples, _ = _file_samples(path, kind, scene_offset, radius, max_neighbours, protocol)
    return samples, samples.notes.get("short_scenes", 0)


@dataclass(frozen=True)
class Window:
    """One sample before centring: its scene, its 21 frames, its agents (pedestrian ids in slot order)
    and their positions."""

    scene: int
    frames: list[int]
    peds: list[int]
    xy: np.ndarray  # (T, k, 2), NaN = not seen


def file_windows(path: Path, kind: str, scene_offset: int = 0, radius: float = 6.0, max_neighbours: int = 16,
                 protocol: str = protocols.DEFAULT_PROTOCOL
                 ) -> tuple[list[Window], dict[tuple[int, int], dict[str, Any]], int, dict[str, int]]:
    """The windows of one file, its tracks, its number of scenes, and what was left out (reason -> count)."""
    rule = protocols.protocol(protocol)
    scenes, tracks = read_ndjson(path, kind)
    by_frame: dict[int, list[int]] = {}
    for f, p in tracks:  # file order within each frame
        by_frame.setdefault(f, []).append(p)
    all_frames = sorted(by_frame)
    notes: dict[str, int] = {}
    picked: list[Window] = []
    for k, sc in enumerate(scenes):
        in_range = all_frames[bisect.bisect_left(all_frames, sc["s"]) : bisect.bisect_right(all_frames, sc["e"])]
        rows = [(f, p) for f in in_range for p in by_frame[f]]
        picked += _scene_windows(scene_offset + k, sc["p"], rows, tracks, radius, max_neighbours, rule, notes)
    if not picked:
        raise DataError(_no_sample(path, scenes, tracks, all_frames, notes))
    return picked, tracks, len(scenes), notes


def _file_samples(path: Path, kind: str, scene_offset: int, radius: float, max_neighbours: int, protocol: str
                  ) -> tuple[MotionSamples, int]:
    """The samples of one file and its number of scenes; DataError if no sample can be cut from it."""
    picked, tracks, n_scenes, notes = file_windows(path, kind, scene_offset, radius, max_neighbours, protocol)
    A = max(len(w.peds) for w in picked) if protocols.protocol(protocol).per_scene else 1 + max_neighbours
    return _assemble(picked, tracks, FORMATS[kind], A, notes), n_scenes


def _scene_windows(scene: int, primary: int, rows: list[tuple[int, int]], tracks: dict[tuple[int, int], Any],
                   radius: float, max_neighbours: int, rule: protocols.Protocol, notes: dict[str, int]
                   ) -> list[Window]:
    """The windows of one scene (``rows``: its (frame, pedestrian) tracks, frame by frame, in file order)."""
    frames = sorted({f for f, p in rows if p == primary})
    starts = protocols.window_starts(len(frames))
    if not starts:
        notes["short_scenes"] = notes.get("short_scenes", 0) + 1
        notes["short_scene_frames"] = notes.get("short_scene_frames", 0) + len(frames)
        return []
    notes["tail_frames"] = notes.get("tail_frames", 0) + len(frames) - starts[-1] - SEQ_LEN
    peds = protocols.appearance_order(primary, rows, set(frames))
    grid = np.array([[_fields(tracks.get((f, p)), ("x", "y")) for p in peds] for f in frames])  # (F, M, 2)
    scene_agents = protocols.social_transmotion_agents(grid, radius) if rule.per_scene else None
    out = []
    for j in starts:
        window, wframes = grid[j : j + SEQ_LEN], frames[j : j + SEQ_LEN]
        if np.isnan(window[OBS_LEN - 1, 0]).any():
            notes["no_origin"] = notes.get("no_origin", 0) + 1
            continue
        if rule.skip_gaps and protocols.has_gap(wframes):
            notes["gap_windows"] = notes.get("gap_windows", 0) + 1
            continue
        agents = scene_agents if scene_agents is not None else protocols.dpt_agents(window, radius, max_neighbours)
        out.append(Window(scene, wframes, [peds[a] for a in agents], window[:, agents]))
    return out


def _assemble(picked: list[Window], tracks: dict[tuple[int, int], dict[str, Any]], cues: tuple[CueField, ...],
              A: int, notes: dict[str, int]) -> MotionSamples:
    """The windows as samples of ``A`` slots, centred on each primary's last observed position."""
    centred = [centre(w.xy, np.arange(len(w.peds)), A) for w in picked]
    values = [{c.name: _cue(tracks, w.frames, w.peds, c, A) for c in cues} for w in picked]
    return MotionSamples(
        np.stack([c[0] for c in centred]),
        np.stack([c[1] for c in centred]),
        np.stack([c[2] for c in centred]),
        np.array([(w.scene, w.frames[0], w.peds[0]) for w in picked], dtype=np.int64),
        {c.name: np.stack([v[c.name][0] for v in values]) for c in cues},
        {c.name: np.stack([v[c.name][1] for v in values]) for c in cues},
        add_notes(notes),
    )


def _no_sample(path: Path, scenes: list[dict[str, Any]], tracks: dict[tuple[int, int], Any], frames: list[int],
               notes: dict[str, int]) -> str:
    first = scenes[0]
    have = sum((f, first["p"]) in tracks for f in frames if first["s"] <= f <= first["e"])
    why = [f"{n} window(s) had a gap in the primary's frames" for n in [notes.get("gap_windows", 0)] if n]
    why += [f"{n} window(s) had no primary position at the last observed step" for n in [notes.get("no_origin", 0)]
            if n]
    also = f"; {' and '.join(why)}" if why else ""
    return (f"{path}: none of its {len(scenes)} scene(s) can be cut into a sample: each needs at least {SEQ_LEN} "
            f"frames of its primary pedestrian between its frames 's' and 'e' (the first scene, pedestrian "
            f"{first['p']} from frame {first['s']} to {first['e']}, has {have}){also}; drop this file or fix its "
            "scenes")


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


def load_split(root: Path, split: str, kind: str, radius: float = 6.0, max_neighbours: int = 16,
               protocol: str = protocols.DEFAULT_PROTOCOL) -> MotionSamples:
    """The samples of every file of one split (files in name order; ``notes`` count what was left out)."""
    parts, offset = [], 0
    for path in split_files(root, split):
        part, n_scenes = _file_samples(path, kind, offset, radius, max_neighbours, protocol)
        parts.append(part)
        offset += n_scenes
    return concat(parts)
