"""The route-following robot (``robot_policy="route"``): pure pursuit on a circular route, a differential-drive
base, a safety field that slows and stops it for people ahead; checked by hand and on simulated data."""

from __future__ import annotations

import numpy as np
import pytest

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.motion.data.route import RouteRobot, field_speed_factor, pursuit_curvature
from mergekit_dpt.motion.data.simulator import CrowdSimConfig, simulate

ROUTE = CrowdSimConfig(robot_policy="route", robot_speed=0.8, robot_max_accel=0.5, robot_clearance=0.3,
                       route_radius_min=2.5, route_radius_max=5.0, yield_fraction=0.8, robot_repulsion=6.0,
                       robot_repulsion_range=0.8, robot_fov_weight=0.1, yield_slowdown=0.3)


def _robot_on(cfg: CrowdSimConfig, radius: float, turn: float, heading: float) -> RouteRobot:
    robot = RouteRobot(cfg, 1, np.random.default_rng(0))
    robot.radius, robot.centre = np.array([radius]), np.zeros((1, 2))
    robot.turn, robot.heading = np.array([turn]), np.array([heading])
    return robot


def test_pure_pursuit_curvature_by_hand() -> None:
    # on the route, heading along it: the chord to the lookahead point (arc L) leaves the tangent at
    # L / (2R) and is 2R sin(L / 2R) long, so kappa = 2 sin(alpha) / chord = 1 / R, signed by the turn
    for radius, turn in ((3.0, 1.0), (4.5, -1.0)):
        robot = _robot_on(ROUTE, radius, turn, turn * np.pi / 2)  # at (R, 0), tangent
        assert pursuit_curvature(robot, np.array([[radius, 0.0]]))[0] == pytest.approx(turn / radius)
    # 0.5 m outside a counter-clockwise route of 3 m, heading +y: the target (3 cos 1/3, 3 sin 1/3) lies
    # to the left, so it turns left by more than the route's curvature
    robot = _robot_on(ROUTE, 3.0, 1.0, np.pi / 2)
    target = 3.0 * np.array([np.cos(1 / 3), np.sin(1 / 3)])
    to_t = target - np.array([3.5, 0.0])
    alpha = np.arctan2(to_t[1], to_t[0]) - np.pi / 2
    want = 2 * np.sin(alpha) / np.hypot(*to_t)
    assert pursuit_curvature(robot, np.array([[3.5, 0.0]]))[0] == pytest.approx(want)
    assert want > 1 / 3


def test_safety_field_by_hand() -> None:
    cfg = ROUTE  # strip half-width 2 * 0.3 + 0.3 = 0.9 m; slow from a 2 m gap, stop at 0.5 m
    heading = np.array([0.0])  # driving along +x

    def factor(*people: tuple[float, float]) -> float:
        pos = np.array([[(0.0, 0.0), *people]])
        return float(field_speed_factor(cfg, pos, heading)[0])

    assert factor((5.0, 0.0)) == 1.0  # gap 4.4 m: clear
    assert factor((1.85, 0.5)) == pytest.approx((1.25 - 0.5) / 1.5)  # gap 1.25 m in the strip
    assert factor((1.85, 1.0)) == 1.0 and factor((-1.0, 0.0)) == 1.0  # beside the strip / behind
    assert factor((1.0, 0.0)) == 0.0  # gap 0.4 m: protective field, stop
    assert factor((5.0, 0.0), (1.85, -0.2)) == pytest.approx(0.5)  # the nearest in the strip counts


def test_bad_route_config() -> None:
    with pytest.raises(ParameterError, match="route_radius"):
        CrowdSimConfig(robot_policy="route", route_radius_max=9.0)
    with pytest.raises(ParameterError, match="robot_stop_distance"):
        CrowdSimConfig(robot_policy="route", robot_stop_distance=2.0, robot_slow_distance=1.0)


def _kinematics(pos: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Speed (E, T-1) and turn rate (E, T-2; rad/s) of tracks (E, T, 2)."""
    d = np.diff(pos, axis=1)
    heading = np.arctan2(d[..., 1], d[..., 0])
    return np.linalg.norm(d, axis=-1) / dt, np.angle(np.exp(1j * np.diff(heading, axis=1))) / dt


def test_the_robot_drives_its_circular_route_with_a_persistent_turn_rate() -> None:
    pos, gen = simulate(ROUTE, 24, np.random.default_rng(0))
    robot = pos[:, :, 0].astype(np.float64)  # (E, T, 2)
    assert (gen[:, :, 0] == 0).all()  # it never leaves: one robot per episode
    for track in robot:  # an algebraic circle fit: x^2 + y^2 = 2 a x + 2 b y + c
        A = np.column_stack([2 * track, np.ones(len(track))])
        (a, b, c), *_ = np.linalg.lstsq(A, (track**2).sum(axis=1), rcond=None)
        r = np.sqrt(c + a * a + b * b)
        assert ROUTE.route_radius_min - 0.1 < r < ROUTE.route_radius_max + 0.1
        assert np.abs(np.hypot(*(track - [a, b]).T) - r).max() < 0.15  # on its circle throughout
    speed, turn = _kinematics(robot, ROUTE.dt)
    moving = (speed[:, 1:] > 0.3) & (speed[:, :-1] > 0.3)
    assert np.abs(turn[moving]).max() <= ROUTE.robot_max_turn_rate + 1e-6  # the base's limit
    # the turn rate over 9 steps predicts the next 12 (people: no such persistence)
    obs, fut = _window_turn_rates(turn, moving)
    assert np.corrcoef(obs, fut)[0, 1] > 0.9
    assert np.median(np.abs(fut)) > 0.8 * ROUTE.robot_speed / ROUTE.route_radius_max


def _window_turn_rates(turn: np.ndarray, moving: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean turn rate over the 9 observed and the 12 future steps of every 21-step window where the agent
    moves throughout."""
    obs, fut = [], []
    for e in range(turn.shape[0]):
        for s in range(0, turn.shape[1] - 19, 2):
            if moving[e, s : s + 19].all():
                obs.append(turn[e, s : s + 7].mean())
                fut.append(turn[e, s + 7 : s + 19].mean())
    assert len(obs) > 50
    return np.array(obs), np.array(fut)


def test_pedestrians_have_no_persistent_turn_rate() -> None:
    pos, gen = simulate(ROUTE, 12, np.random.default_rng(1))
    people = pos[:, :, 1:].transpose(0, 2, 1, 3).reshape(-1, pos.shape[1], 2).astype(np.float64)
    same = (gen[:, 1:, 1:] == gen[:, :-1, 1:]).transpose(0, 2, 1).reshape(len(people), -1)
    speed, turn = _kinematics(people, ROUTE.dt)
    moving = (speed[:, 1:] > 0.3) & (speed[:, :-1] > 0.3) & same[:, 1:] & same[:, :-1]
    obs, fut = _window_turn_rates(turn, moving)
    assert abs(np.corrcoef(obs, fut)[0, 1]) < 0.5


def test_the_robot_slows_and_stops_for_people_ahead_and_resumes() -> None:
    cfg = ROUTE
    pos, _ = simulate(cfg, 40, np.random.default_rng(2))
    robot = pos[:, :, 0].astype(np.float64)
    d = np.diff(robot, axis=1)  # (E, T-1, 2): its displacement over each step
    speed = np.linalg.norm(d, axis=-1) / cfg.dt
    heading = np.arctan2(d[..., 1], d[..., 0])
    # the gap to the nearest person in its strip ahead at the start of each step, from the recorded data
    start = pos[:, :-1].astype(np.float64)
    E, T = speed.shape
    gap = np.array([[_gap_ahead(cfg, start[e, t], heading[e, t]) for t in range(T)] for e in range(E)])
    ok = speed > 0.05  # a heading is defined
    clear, close = ok & (gap > cfg.robot_slow_distance + 1.0), ok & (gap < cfg.robot_stop_distance + 0.3)
    assert clear.sum() > 200 and close.sum() > 5
    assert np.median(speed[clear]) > 0.9 * cfg.robot_speed  # cruises when the way is clear
    assert np.median(speed[close]) < 0.5 * cfg.robot_speed  # crawls or stands with someone right ahead
    assert speed.max() <= cfg.robot_speed + 1e-4
    assert np.abs(np.diff(speed, axis=1)).max() <= cfg.robot_max_accel * cfg.dt + 0.05  # its own accel
    resumed = _resumes_after_stops(speed, within=10)
    assert len(resumed) >= 5 and np.mean(resumed) > 0.75  # it stops, then drives on once the way is clear


def _resumes_after_stops(speed: np.ndarray, within: int) -> list[bool]:
    """For every stop (speed < 0.05 m/s) with ``within`` recorded steps after it: does the robot drive at over
    half its cruise speed again within them?"""
    out = []
    for s in speed:
        stopped = s < 0.05
        ends = np.flatnonzero(stopped[:-1] & ~stopped[1:]) + 1  # first step moving again after a stop
        out += [bool((s[t : t + within] > 0.5 * ROUTE.robot_speed).any()) for t in ends if t + within <= len(s)]
    return out


def _gap_ahead(cfg: CrowdSimConfig, p: np.ndarray, heading: float) -> float:
    """Free gap (m) to the nearest person in the robot's strip ahead, one step written out by hand."""
    e = np.array([np.cos(heading), np.sin(heading)])
    best = np.inf
    for q in p[1:]:
        rel = q - p[0]
        ahead, side = rel @ e, abs(rel[0] * e[1] - rel[1] * e[0])
        if ahead > 0 and side < 2 * cfg.agent_radius + cfg.robot_clearance:
            best = min(best, ahead - 2 * cfg.agent_radius)
    return float(best)
