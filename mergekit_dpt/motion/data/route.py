"""A route-following service robot for the crowd simulator (``robot_policy="route"``).

The robot patrols a closed circular route (a guide or delivery robot circling an exhibit or a
hall; centre, radius and direction drawn per episode) with a **pure-pursuit** path tracker
(Coulter 1992): it steers towards the point of the route ``route_lookahead`` metres ahead, with the
curvature ``kappa = 2 sin(alpha) / L`` of the arc through that point, ``alpha`` the target's bearing
in the robot's frame. Its base is a **differential drive** (unicycle kinematics): it moves along its
heading only, its angular velocity ``omega = v kappa`` bounded by ``robot_max_turn_rate``, its speed
changing by at most ``robot_max_accel``. On the route the turn rate settles at ``v / R`` and persists
across the observed steps, so the future curves (constant velocity cannot extrapolate a turn).

It does not steer around people: like a driverless industrial truck with a safety laser scanner
(protective and warning fields, ISO 3691-4:2020) it slows down when a person is in a strip of width
``2 (2 r + robot_clearance)`` ahead within ``robot_slow_distance`` of its body, stops at
``robot_stop_distance``, and resumes with its own acceleration limit once the way is clear, so its
speed depends on the scene. The people go around it (the simulator's pedestrian model).
"""

from __future__ import annotations

from typing import Any

import numpy as np


class RouteRobot:
    """Route, heading and speed of the robot in E episodes."""

    def __init__(self, cfg: Any, n_episodes: int, rng: np.random.Generator) -> None:
        self.cfg = cfg
        E = n_episodes
        self.radius = rng.uniform(cfg.route_radius_min, cfg.route_radius_max, E)  # (E,)
        lim = (cfg.room / 2 - 1.0 - self.radius)[:, None]  # the whole route stays 1 m inside the area
        self.centre = rng.uniform(-1.0, 1.0, (E, 2)) * lim  # (E, 2)
        self.turn = rng.choice([-1.0, 1.0], E)  # (E,) +1 counter-clockwise
        phase = rng.uniform(0, 2 * np.pi, E)
        self.heading = phase + self.turn * np.pi / 2  # tangent to the route
        self.speed = np.full(E, float(cfg.robot_speed))

    def start_position(self) -> np.ndarray:
        """(E, 2): on the route, at the point its heading is tangent to."""
        phase = self.heading - self.turn * np.pi / 2
        return self.centre + self.radius[:, None] * np.stack([np.cos(phase), np.sin(phase)], -1)

    def velocity(self) -> np.ndarray:
        """(E, 2) the robot's velocity: along its heading at its speed."""
        return self.speed[:, None] * np.stack([np.cos(self.heading), np.sin(self.heading)], -1)

    def step(self, pos: np.ndarray, h: float) -> np.ndarray:
        """Advances heading and speed by ``h`` seconds given every agent's ``pos`` (E, M, 2), agent 0 the
        robot; returns its new velocity (E, 2)."""
        cfg = self.cfg
        omega = np.clip(self.speed * pursuit_curvature(self, pos[:, 0]), -cfg.robot_max_turn_rate,
                        cfg.robot_max_turn_rate)
        target = cfg.robot_speed * field_speed_factor(cfg, pos, self.heading)
        dv = np.clip(target - self.speed, -cfg.robot_max_accel * h, cfg.robot_max_accel * h)
        self.speed = self.speed + dv
        self.heading = self.heading + h * omega
        return self.velocity()


def pursuit_curvature(robot: RouteRobot, p0: np.ndarray) -> np.ndarray:
    """(E,) the pure-pursuit curvature (1/m, + to the left) from position ``p0`` (E, 2) to the route's
    point ``route_lookahead`` ahead of the robot's projection onto it."""
    rel = p0 - robot.centre
    phase = np.arctan2(rel[:, 1], rel[:, 0]) + robot.turn * robot.cfg.route_lookahead / robot.radius
    target = robot.centre + robot.radius[:, None] * np.stack([np.cos(phase), np.sin(phase)], -1)
    to_t = target - p0
    dist = np.maximum(np.linalg.norm(to_t, axis=-1), 1e-6)
    alpha = np.arctan2(to_t[:, 1], to_t[:, 0]) - robot.heading
    return np.asarray(2.0 * np.sin(alpha) / dist)


def field_speed_factor(cfg: Any, pos: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """(E,) the share of its cruise speed the robot may drive at: 1 with no one in its warning field,
    falling linearly to 0 at the protective field (``robot_stop_distance`` between the bodies)."""
    e = np.stack([np.cos(heading), np.sin(heading)], -1)  # (E, 2)
    rel = pos[:, 1:] - pos[:, :1]  # (E, M-1, 2) the people relative to the robot
    ahead = rel[..., 0] * e[:, None, 0] + rel[..., 1] * e[:, None, 1]
    side = np.abs(rel[..., 0] * e[:, None, 1] - rel[..., 1] * e[:, None, 0])
    in_strip = (ahead > 0) & (side < 2 * cfg.agent_radius + cfg.robot_clearance)
    gap = np.where(in_strip, ahead - 2 * cfg.agent_radius, np.inf).min(axis=-1)  # (E,)
    span = max(cfg.robot_slow_distance - cfg.robot_stop_distance, 1e-6)
    return np.asarray(np.clip((gap - cfg.robot_stop_distance) / span, 0.0, 1.0))
