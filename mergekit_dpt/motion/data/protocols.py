"""How one JRDB / JTA scene becomes samples: windows, which agents, in which slot order.

A scene names a primary pedestrian and a frame range; its frames are the primary's frames in that
range. Both protocols cut them into windows of 21 frames (9 observed + 12 future) at stride 21 from
the first (a 42-frame scene gives 2 samples, a 15-frame one none; the frames after the last full
window are left out and counted). The primary is slot 0. They differ in the neighbours:

``dpt`` (the default, ours): per window, the neighbours present at all 9 observed steps that come
within ``radius`` of the primary at an observed step (the future is never looked at); the
``max_neighbours`` nearest at the last observed step are kept, nearest first. A window whose
primary frames are not evenly spaced (a gap) is left out and counted.

``social-transmotion`` (Social-Transmotion's loader, ``utils/data.py`` and the datasets'
``initialize``, reimplemented from its behaviour): per *scene*, before windowing, every pedestrian
seen at a frame of the primary, present at the scene's first 9 frames, whose squared distance to the
primary is below ``radius**2`` at some frame of the scene (future included); no cap; slots in order
of first appearance in the file within the scene's frame range (frame by frame, in file order within
a frame). Every window of the scene has these agents. The paper's numbers were made this way.

Training rotation (:class:`Protocol` ``rotate_jta``): ``dpt`` rotates JRDB and JTA, the trajectory and
the 3D pose together; ``social-transmotion`` rotates JRDB's trajectory only and leaves JTA unrotated,
as Social-Transmotion's training code does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mergekit_dpt.errors import DataError
from mergekit_dpt.motion.data.samples import OBS_LEN, SEQ_LEN, select_neighbours


@dataclass(frozen=True)
class Protocol:
    name: str
    per_scene: bool  # neighbours chosen once per scene (any frame, no cap, file order) instead of per window
    skip_gaps: bool  # leave out (and count) windows whose primary frames are not evenly spaced
    rotate_jta: bool  # training rotation on JTA too (trajectory and 3D pose together); JRDB always rotates
    agent_slots: int | None  # agent slots a model needs (None: 1 + max_neighbours)


PROTOCOL_TABLE = {
    "dpt": Protocol("dpt", per_scene=False, skip_gaps=True, rotate_jta=True, agent_slots=None),
    # no cap: as many slots as Social-Transmotion's agent-slot table
    "social-transmotion": Protocol("social-transmotion", per_scene=True, skip_gaps=False, rotate_jta=False,
                                   agent_slots=1000),
}
PROTOCOLS = tuple(PROTOCOL_TABLE)
DEFAULT_PROTOCOL = "dpt"


def protocol(name: str) -> Protocol:
    """The protocol called ``name``; DataError naming the known ones otherwise."""
    if name not in PROTOCOL_TABLE:
        raise DataError(f"unknown data protocol {name!r}; choose one of {PROTOCOLS}")
    return PROTOCOL_TABLE[name]


def window_starts(n_frames: int, length: int = SEQ_LEN) -> list[int]:
    """The first frame index of every window: ``0, length, 2 * length, ...`` while a whole one fits."""
    return list(range(0, n_frames - length + 1, length))


def appearance_order(primary: int, rows_in_file_order: list[tuple[int, int]], frames: set[int]) -> list[int]:
    """The primary, then every other pedestrian with a row at one of the primary's ``frames``, in order of
    first appearance among ``rows_in_file_order`` ((frame, pedestrian) of the scene's range, frame by frame)."""
    seen_at_primary = {p for f, p in rows_in_file_order if f in frames}
    order = [primary]
    for _, p in rows_in_file_order:
        if p not in order and p in seen_at_primary:
            order.append(p)
    return order


def social_transmotion_agents(grid: np.ndarray, radius: float = 6.0, obs_len: int = OBS_LEN) -> np.ndarray:
    """Indices into ``grid`` (F, M, 2; NaN = absent; column 0 the primary) of the agents of every window.

    The primary, then (in column order) each pedestrian present at the first ``obs_len`` frames of the
    scene whose squared distance to the primary is below ``radius**2`` at some frame where both are seen.
    """
    present = ~np.isnan(grid[:obs_len, :, 0]).any(axis=0)  # (M,)
    d2 = np.sum(np.square(grid - grid[:, :1]), axis=-1)  # (F, M), NaN where either is absent
    near = np.where(np.isnan(d2), np.inf, d2).min(axis=0) < radius**2
    keep = present & near
    keep[0] = True
    return np.flatnonzero(keep).astype(np.int64)


def has_gap(frames: list[int]) -> bool:
    """Whether a window's frames are not evenly spaced."""
    return len(set(np.diff(frames).tolist())) > 1


def dpt_agents(window: np.ndarray, radius: float, max_neighbours: int) -> np.ndarray:
    """Indices into ``window`` (T, M, 2) of the primary (column 0) and its nearest observed neighbours."""
    return select_neighbours(window, 0, radius, max_neighbours)
