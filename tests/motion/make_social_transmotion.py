"""Write the Social-Transmotion-format fixture under ``tests/motion/data/social_transmotion/``.

``python tests/motion/make_social_transmotion.py`` rewrites it; the files are committed. The layout is
the one Social-Transmotion's loader reads: ``jrdb_2dbox/{train,val,test}/*.ndjson`` and
``jta_all_visual_cues/{train,val,test}/*.ndjson``, one ``{"scene": ...}`` or ``{"track": ...}`` per line,
JRDB frames 6 apart at 2.5 fps, a pedestrian not seen at a frame as a track with ``"x": NaN, "y": NaN``.
``test/`` holds the scenes the tests reason about (see ``SCENES`` and ``test_social_transmotion.py``);
``train/`` and ``val/`` hold one small scene each so that every split builds.

JRDB ``test/scenes.ndjson`` (positions in metres; a neighbour's offset from the primary is constant
unless noted):

* scene 0, frames 0..120 (21 frames), primary 1 walking +x at 0.4 m per step, with a NaN row at
  step 15 (a missing future ground-truth step). 18 neighbours 2..19 at the distances of ``RADII``
  (so the default cap of 16 drops 4 and 14); 20 is 8 m away while observed and 1 m away at the end
  (close only in the future); 21 has a NaN row at step 4 (missing while observed); 23 is 10 m away;
  25 appears at step 3; 9 has NaN rows at steps 15..20. Rows of a frame are in the order of ``ORDER_A``
  (not the distance order).
* scene 1, frames 1002..1248 (42 frames), primary 30: 31 beside it (1 m) throughout, 33 (1.5 m) only in
  the first 21 frames, 32 (1.2 m) only in the last 21. Rows in the order 31, 33, 30, 32.
* scene 2, frames 2004..2088 (15 frames), primary 40 and 41: too short.
* scene 3, frames 3000..3132 (23 frames), primary 50 with a NaN row at step 8 (no origin) and 51.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

ROOT = Path(__file__).parent / "data" / "social_transmotion"
NAN = math.nan
RADII = {2: 3.0, 3: 1.0, 4: 5.5, 5: 2.0, 6: 4.0, 7: 0.8, 8: 5.0, 9: 1.5, 10: 3.5, 11: 2.5, 12: 4.5, 13: 1.2,
         14: 5.8, 15: 2.2, 16: 3.2, 17: 4.2, 18: 5.2, 19: 0.9}
ORDER_A = [23, 14, 20, 3, 1, 19, 8, 2, 21, 12, 7, 5, 16, 9, 4, 25, 11, 18, 6, 13, 10, 17, 15]


def r(v: float) -> float:
    return v if math.isnan(v) else round(v, 4)


def jrdb_track(f: int, p: int, x: float, y: float) -> dict[str, Any]:
    """A JRDB track: position, 3D box (h, w, l, rot_z), 2D box in panorama pixels."""
    seen = not math.isnan(x)
    box = [100.0 * p + 2 * f, 40.0 + p, 30.0, 100.0 + 0.5 * f] if seen else [NAN] * 4
    return {"track": {"f": f, "p": p, "x": r(x), "y": r(y), "h": 1.7, "w": 0.5, "l": 0.4, "rot_z": r(0.1 * p),
                      "bb_left": box[0], "bb_top": box[1], "bb_width": box[2], "bb_height": box[3]}}


def jta_track(f: int, p: int, x: float, y: float, heading: float) -> dict[str, Any]:
    """A JTA track: the JRDB fields plus 22 3D joints (ground plane x, y as the trajectory; z up) placed
    around the pedestrian and turned with its ``heading``, and 22 2D joints (pixels)."""
    t = jrdb_track(f, p, x, y)["track"]
    t["rot_z"] = r(heading)
    c, s = math.cos(heading), math.sin(heading)
    for j in range(22):
        fwd, side = 0.02 * (j % 5) - 0.04, 0.03 * (j % 3) - 0.03  # in the pedestrian's own frame
        t |= {f"x{j}": r(x + c * fwd - s * side), f"y{j}": r(y + s * fwd + c * side), f"z{j}": r(0.08 * j)}
    for j in range(22):
        t |= {f"xx{j}": r(500.0 + 3 * p + j + 0.5 * f), f"yy{j}": r(200.0 + 2 * j)}
    return {"track": t}


def scene(i: int, p: int, s: int, e: int) -> dict[str, Any]:
    return {"scene": {"id": i, "p": p, "s": s, "e": e, "fps": 2.5, "tag": [1, []]}}


def scene_a() -> list[dict[str, Any]]:
    lines: list[dict[str, Any]] = [scene(0, 1, 0, 120)]
    for k in range(21):
        px, py = 10.0 + 0.4 * k, 5.0
        pos: dict[int, tuple[float, float]] = {1: (NAN, NAN) if k == 15 else (px, py)}
        for p, rad in RADII.items():
            a = math.radians(20 * p)
            pos[p] = (NAN, NAN) if p == 9 and k >= 15 else (px + rad * math.cos(a), py + rad * math.sin(a))
        pos[20] = (px, py + (8.0 if k <= 8 else 8.0 - 7.0 * (k - 8) / 12))
        pos[21] = (NAN, NAN) if k == 4 else (px, py - 2.0)
        pos[23] = (px + 10.0, py)
        if k >= 3:
            pos[25] = (px - 1.0, py - 1.0)
        lines += [jrdb_track(6 * k, p, *pos[p]) for p in ORDER_A if p in pos]
    return lines


def scene_b() -> list[dict[str, Any]]:
    lines: list[dict[str, Any]] = [scene(1, 30, 1002, 1002 + 6 * 41)]
    for k in range(42):
        f, px = 1002 + 6 * k, -20.0 + 0.3 * k
        pos = {31: (px, 1.0)}
        if k < 21:
            pos[33] = (px, -1.5)
        pos[30] = (px, 0.0)
        if k >= 21:
            pos[32] = (px + 1.2, 0.0)
        lines += [jrdb_track(f, p, *xy) for p, xy in pos.items()]
    return lines


def short_scenes() -> list[dict[str, Any]]:
    lines: list[dict[str, Any]] = [scene(2, 40, 2004, 2004 + 6 * 14), scene(3, 50, 3000, 3000 + 6 * 22)]
    for k in range(15):
        lines += [jrdb_track(2004 + 6 * k, 40, 50.0, 0.3 * k), jrdb_track(2004 + 6 * k, 41, 51.0, 0.3 * k)]
    for k in range(23):
        lines += [jrdb_track(3000 + 6 * k, 50, NAN if k == 8 else 0.3 * k, NAN if k == 8 else 60.0),
                  jrdb_track(3000 + 6 * k, 51, 0.3 * k, 61.0)]
    return lines


def tiny(jta: bool) -> list[dict[str, Any]]:
    lines: list[dict[str, Any]] = [scene(0, 1, 0, 120)]
    for k in range(21):
        if jta:
            lines += [jta_track(12 * k, 1, 0.4 * k, 0.0, 0.0), jta_track(12 * k, 2, 0.4 * k, 1.0, 0.0)]
        else:
            lines += [jrdb_track(6 * k, 1, 0.4 * k, 0.0), jrdb_track(6 * k, 2, 0.4 * k, 1.0)]
    if jta:
        lines[0]["scene"]["e"] = 240
    return lines


def jta_scenes() -> list[dict[str, Any]]:
    """Scene 0: primary 1 walks a quarter circle (radius 4 m, heading turning with it); 2 walks beside it
    0.8 m further out; 3 is 7 m away while observed and 1 m away at the end. Frames 12 apart."""
    lines: list[dict[str, Any]] = [scene(0, 1, 0, 240)]
    for k in range(21):
        a = math.pi / 2 * k / 20
        heading = a + math.pi / 2
        rows = [(2, 4.8 * math.cos(a), 4.8 * math.sin(a)), (1, 4.0 * math.cos(a), 4.0 * math.sin(a))]
        d = 7.0 if k <= 8 else 7.0 - 6.0 * (k - 8) / 12
        rows.append((3, 4.0 * math.cos(a) - d * math.cos(a), 4.0 * math.sin(a) - d * math.sin(a)))
        lines += [jta_track(12 * k, p, x, y, heading) for p, x, y in rows]
    return lines


def write(path: Path, lines: list[dict[str, Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(obj) + "\n" for obj in lines))


def main() -> None:
    write(ROOT / "jrdb_2dbox" / "test" / "scenes.ndjson", scene_a() + scene_b() + short_scenes())
    write(ROOT / "jta_all_visual_cues" / "test" / "scenes.ndjson", jta_scenes())
    for split in ("train", "val"):
        write(ROOT / "jrdb_2dbox" / split / "tiny.ndjson", tiny(jta=False))
        write(ROOT / "jta_all_visual_cues" / split / "tiny.ndjson", tiny(jta=True))


if __name__ == "__main__":
    main()
