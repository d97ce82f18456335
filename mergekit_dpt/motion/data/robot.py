"""The robot's own controller for the crowd simulator: goal-directed, time-to-collision avoidance.

A sampling-based velocity-obstacle controller (Fiorini & Shiller 1998; the candidate-velocity form of
the dynamic window approach, Fox, Burgard & Thrun 1997), vectorised over episodes. At every substep
the robot scores a fan of candidate velocities around its preferred one: the squared deviation from
the preferred velocity plus a penalty that rises as the time to collision with any person drops
below the horizon ``tau`` (the time-to-collision cost of Karamouzas, Skinner & Guy 2014, with the
inflated radius ``2 r + clearance`` so the robot keeps a free gap). The preferred speed follows a
trapezoidal profile: at most ``robot_speed``, accelerating and braking at ``robot_max_accel``, so it
slows down on the way to its goal. No group cohesion and no random force act on the robot.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def candidate_velocities(e: np.ndarray, speed: np.ndarray, n_headings: int, max_turn: float) -> np.ndarray:
    """(E, K, 2) candidates: ``n_headings`` headings within +-max_turn of ``e`` (E, 2) at 1, 2/3, 1/3 and 0 of
    ``speed`` (E,); the last candidate is standing still."""
    angles = np.linspace(-max_turn, max_turn, n_headings)  # (H,)
    c, s = np.cos(angles), np.sin(angles)
    rot = np.stack([c[None] * e[:, None, 0] - s[None] * e[:, None, 1],
                    s[None] * e[:, None, 0] + c[None] * e[:, None, 1]], -1)  # (E, H, 2) unit headings
    fractions = np.array([1.0, 2.0 / 3.0, 1.0 / 3.0])
    moving = (rot[:, None] * (fractions[None, :, None, None] * speed[:, None, None, None])).reshape(len(e), -1, 2)
    return np.concatenate([moving, np.zeros((len(e), 1, 2))], axis=1)  # (E, 3H + 1, 2)


def time_to_collision(rel_pos: np.ndarray, rel_vel: np.ndarray, radius: float) -> np.ndarray:
    """Seconds until two discs ``radius`` apart (centre distance) touch; inf if they never do.

    ``rel_pos`` (E, 1, M, 2): the others relative to the robot; ``rel_vel`` (E, K, M, 2): the robot's
    candidate velocity relative to theirs. Already overlapping and approaching: 0; receding: inf.
    """
    return _ttc(rel_pos[..., 0], rel_pos[..., 1], rel_vel[..., 0], rel_vel[..., 1], radius)


def _ttc(px: np.ndarray, py: np.ndarray, vx: np.ndarray, vy: np.ndarray, radius: float) -> np.ndarray:
    """:func:`time_to_collision` on separate x / y components (contiguous arrays, no einsum: the
    controller runs at every substep, and this is most of its cost)."""
    a = vx * vx + vy * vy
    b = px * vx + py * vy  # > 0: approaching
    c = px * px + py * py - radius**2
    disc = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (b - np.sqrt(np.maximum(disc, 0.0))) / np.maximum(a, 1e-12)
    t = np.where((disc > 0) & (b > 0), t, np.inf)
    return np.where(c <= 0, np.where(b > 0, 0.0, np.inf), t)


def robot_acceleration(cfg: Any, pos: np.ndarray, vel: np.ndarray, goal: np.ndarray,
                       present: np.ndarray | None = None) -> np.ndarray:
    """(E, 2) acceleration of the robot (agent 0) towards its best candidate velocity.

    ``pos``/``vel`` (E, M, 2) of every agent, ``goal`` (E, 2) the robot's; ``present`` (E, M) masks agents
    that count (default: all but the robot).
    """
    p0, v0 = pos[:, 0], vel[:, 0]
    to_goal = goal - p0
    dist = np.linalg.norm(to_goal, axis=-1)  # (E,)
    e = to_goal / np.maximum(dist, 1e-6)[:, None]
    pref_speed = np.minimum(cfg.robot_speed, np.sqrt(2 * cfg.robot_max_accel * np.maximum(dist, 0.0)))
    cand = candidate_velocities(e, pref_speed, cfg.robot_headings, np.radians(cfg.robot_max_turn))  # (E, K, 2)
    rel_pos = (pos[:, 1:] - p0[:, None])[:, None]  # (E, 1, M-1, 2)
    vx = cand[:, :, None, 0] - vel[:, None, 1:, 0]  # (E, K, M-1): the candidates relative to each person
    vy = cand[:, :, None, 1] - vel[:, None, 1:, 1]
    ttc = _ttc(rel_pos[..., 0], rel_pos[..., 1], vx, vy, 2 * cfg.agent_radius + cfg.robot_clearance)  # (E, K, M-1)
    if present is not None:
        ttc = np.where(present[:, None, 1:], ttc, np.inf)
    tau = cfg.robot_horizon
    danger = np.clip((tau - ttc) / tau, 0.0, 1.0).max(axis=-1)  # (E, K): 1 = contact now
    pref = pref_speed[:, None, None] * e[:, None]
    scale = max(cfg.robot_speed, 1e-6) ** 2
    cost = np.sum((cand - pref) ** 2, axis=-1) / scale + cfg.robot_ttc_weight * danger**2
    best = np.take_along_axis(cand, np.argmin(cost, axis=1)[:, None, None], axis=1)[:, 0]  # (E, 2)
    acc = (best - v0) / cfg.robot_relax
    norm = np.linalg.norm(acc, axis=-1, keepdims=True)
    limit = cfg.robot_max_accel
    return np.asarray(np.where(norm > limit, acc * limit / np.maximum(norm, 1e-9), acc))
