from __future__ import annotations

import numpy as np
import pytest

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.motion.data.simulator import CrowdSimConfig, sim_preset, simulate, simulate_samples


def test_same_seed_same_samples_other_seed_other_samples() -> None:
    a, b, c = simulate_samples(300, 7), simulate_samples(300, 7), simulate_samples(300, 8)
    for field in ("traj", "valid", "origin", "meta"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert not np.allclose(a.traj, c.traj)


def test_sample_layout_and_neighbour_rule() -> None:
    s = simulate_samples(400, 0, radius=6.0, max_neighbours=5)
    assert s.traj.shape == (400, 6, 21, 2) and s.traj.dtype == np.float32
    assert s.valid[:, 0].all()  # the robot is one person over the whole window
    np.testing.assert_allclose(s.traj[:, 0, 8], 0.0)  # robot-centred at the last observed step
    real = s.valid[:, :, 8]
    assert (s.valid[:, :, :9] == real[:, :, None]).all()  # neighbours are present at all observed steps
    d_obs = np.linalg.norm(s.traj[:, 1:, :9], axis=-1).min(axis=-1)
    assert (d_obs[real[:, 1:]] < 6.0).all()
    d_last = np.where(real[:, 1:], np.linalg.norm(s.traj[:, 1:, 8], axis=-1), np.inf)
    assert (d_last[:, :-1] <= d_last[:, 1:]).all()  # nearest first, padding last
    assert (s.traj[~s.valid] == 0).all()
    assert real[:, 1:].sum(axis=1).mean() > 2  # a crowd, not an empty room


def test_people_walk_at_pedestrian_speeds_and_stay_apart() -> None:
    pos, gen = simulate(CrowdSimConfig(), 20, np.random.default_rng(0))
    step = np.linalg.norm(np.diff(pos, axis=1), axis=-1) / 0.4
    same = gen[:, 1:] == gen[:, :-1]
    assert 0.8 < np.median(step[same]) < 1.5
    d = np.linalg.norm(pos[:, :, :, None] - pos[:, :, None], axis=-1)
    d[:, :, np.arange(d.shape[2]), np.arange(d.shape[2])] = np.inf
    assert np.median(d.min(axis=-1)) > 0.6


def test_bad_config() -> None:
    with pytest.raises(ParameterError):
        CrowdSimConfig(steps=10)
    with pytest.raises(ParameterError):
        simulate_samples(0, 0)


def _robot_gaps(cfg: CrowdSimConfig, episodes: int, seed: int) -> np.ndarray:
    """Free gap (m) between the robot and its nearest person at each recorded step where nobody has just
    entered (a person spawning beside the robot is no avoidance failure)."""
    pos, gen = simulate(cfg, episodes, np.random.default_rng(seed))
    gap = np.linalg.norm(pos[:, :, 1:] - pos[:, :, :1], axis=-1) - 2 * cfg.agent_radius  # (E, T, M-1)
    stable = np.zeros_like(gap, bool)
    stable[:, 3:] = True
    for k in range(1, 4):
        stable[:, k:] &= (gen[:, k:, 1:] == gen[:, :-k, 1:]) & (gen[:, k:, :1] == gen[:, :-k, :1])
    nearest = np.where(stable, gap, np.inf).min(axis=-1)
    return nearest[np.isfinite(nearest)]


def test_robot_controller_keeps_its_clearance() -> None:
    robot, social = sim_preset("robot-ttc"), sim_preset("social")
    gaps, legacy = _robot_gaps(robot, 30, 0), _robot_gaps(social, 30, 0)
    assert len(gaps) > 1000
    # its full clearance in 90% of the steps; people walking into it (it brakes at only robot_max_accel)
    # make most of the rest
    assert np.percentile(gaps, 10) > robot.robot_clearance
    assert (gaps < robot.robot_clearance / 2).mean() < 0.06
    # as one more social-force walker (the social preset), the robot comes much closer to people
    assert (legacy < robot.robot_clearance / 2).mean() > 2.5 * (gaps < robot.robot_clearance / 2).mean()


def test_robot_follows_its_own_speed_profile_without_noise() -> None:
    cfg = sim_preset("robot-ttc")
    pos, gen = simulate(cfg, 10, np.random.default_rng(2))
    same = gen[:, 1:, 0] == gen[:, :-1, 0]
    speed = np.linalg.norm(np.diff(pos[:, :, 0], axis=1), axis=-1)[same] / cfg.dt
    assert speed.max() <= 1.3 * cfg.robot_speed + 1e-6  # never faster than its cap
    assert abs(np.median(speed) - cfg.robot_speed) < 0.15  # cruises at its own speed, not the crowd's
    assert cfg.ped_speed - np.median(speed) > 0.2


def _speed_behind(cfg: CrowdSimConfig, episodes: int, seed: int) -> tuple[float, float]:
    """Mean speed (m/s) of pedestrians whose nearest agent ahead (within ~45 degrees, 2.5 m) is the robot,
    and of those whose nearest agent ahead is another pedestrian, from the recorded positions."""
    pos, gen = simulate(cfg, episodes, np.random.default_rng(seed))
    vel = (pos[:, 2:] - pos[:, :-2]) / (2 * cfg.dt)  # (E, T-2, M, 2) central differences
    p = pos[:, 1:-1]
    ok = (gen[:, 2:] == gen[:, 1:-1]) & (gen[:, 1:-1] == gen[:, :-2])  # (E, T-2, M): the same person
    speed = np.linalg.norm(vel, axis=-1)
    heading = vel / np.maximum(speed[..., None], 1e-6)
    rel = p[:, :, None] - p[:, :, :, None]  # (E, T-2, i, j, 2): from i to j
    d = np.linalg.norm(rel, axis=-1)
    ahead = (np.einsum("etijc,etic->etij", rel, heading) > 0.7 * d) & (d < 2.5) & ok[:, :, None, :]
    M = p.shape[2]
    ahead[:, :, np.arange(M), np.arange(M)] = False
    dist = np.where(ahead, d, np.inf)
    nearest, seen = dist.argmin(axis=-1), np.isfinite(dist.min(axis=-1)) & ok
    seen[:, :, 0] = False  # pedestrians only
    robot, person = seen & (nearest == 0), seen & (nearest != 0)
    assert robot.sum() > 100 and person.sum() > 1000
    return float(speed[robot].mean()), float(speed[person].mean())


@pytest.mark.parametrize("preset", ["robot", "robot-ttc"])
def test_pedestrians_react_to_the_robot_differently_than_to_each_other(preset: str) -> None:
    behind_robot, behind_person = _speed_behind(sim_preset(preset), 40, 1)
    assert behind_robot < 0.75 * behind_person  # people slow down for the robot, not for each other
    # control: without yielders, people walk behind the same robot as behind a person
    plain_robot, plain_person = _speed_behind(sim_preset(preset, yield_fraction=0.0), 40, 1)
    assert abs(plain_robot - plain_person) < 0.1 * plain_person


def test_social_preset_is_the_default_config_and_presets_check_names() -> None:
    assert sim_preset("social") == CrowdSimConfig()
    assert sim_preset("robot-ttc").robot_policy == "ttc" and sim_preset("robot").robot_policy == "route"
    assert sim_preset("robot", robot_speed=0.5).robot_speed == 0.5
    for name in ("robot", "robot-ttc"):  # the same pedestrians' reaction to either robot
        assert sim_preset(name).yield_fraction == 0.8 and sim_preset(name).robot_repulsion_range == 0.8
    with pytest.raises(ParameterError, match="unknown simulator preset"):
        sim_preset("nope")
    with pytest.raises(ParameterError, match="robot_policy"):
        CrowdSimConfig(robot_policy="teleport")


def test_time_to_collision_by_hand() -> None:
    from mergekit_dpt.motion.data.robot import time_to_collision

    # a person 5 m ahead, closing at 1 m/s, discs touching at 1 m: 4 s; receding: never; overlapping
    # and approaching: now; passing 2 m to the side (never within 1 m): never
    rel_pos = np.array([[[[5.0, 0.0], [5.0, 0.0], [0.5, 0.0], [5.0, 2.0]]]])  # (E=1, 1, M=4, 2)
    rel_vel = np.array([[[[1.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [1.0, 0.0]]]])  # (E, K=1, M, 2)
    ttc = time_to_collision(rel_pos, rel_vel, 1.0)
    assert ttc.shape == (1, 1, 4)
    assert ttc[0, 0, 0] == pytest.approx(4.0) and ttc[0, 0, 2] == 0.0
    assert np.isinf(ttc[0, 0, 1]) and np.isinf(ttc[0, 0, 3])
    # oblique: from (3, 4) closing along -x... solve |(3 - t, 4)| = 4.5 by hand: t = 3 - sqrt(4.25)
    ttc = time_to_collision(np.array([[[[3.0, 4.0]]]]), np.array([[[[1.0, 0.0]]]]), 4.5)
    assert ttc[0, 0, 0] == pytest.approx(3 - np.sqrt(4.5**2 - 16))


def _acceleration_by_loop(cfg: CrowdSimConfig, pos: np.ndarray, vel: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """The controller written out per episode, candidate and person (the reference for the vectorised one)."""
    out = np.zeros((len(pos), 2))
    r = 2 * cfg.agent_radius + cfg.robot_clearance
    for e in range(len(pos)):
        to_goal = goal[e] - pos[e, 0]
        d = float(np.hypot(*to_goal))
        unit = to_goal / max(d, 1e-6)
        v_pref = min(cfg.robot_speed, np.sqrt(2 * cfg.robot_max_accel * d))
        best, best_cost = np.zeros(2), np.inf
        angles = np.linspace(-np.radians(cfg.robot_max_turn), np.radians(cfg.robot_max_turn), cfg.robot_headings)
        cands = [f * v_pref * np.array([np.cos(a) * unit[0] - np.sin(a) * unit[1],
                                        np.sin(a) * unit[0] + np.cos(a) * unit[1]])
                 for f in (1.0, 2 / 3, 1 / 3) for a in angles] + [np.zeros(2)]
        for c in cands:
            danger = 0.0
            for j in range(1, pos.shape[1]):
                p, v = pos[e, j] - pos[e, 0], c - vel[e, j]
                a, b, cc = v @ v, p @ v, p @ p - r * r
                disc = b * b - a * cc
                t = 0.0 if cc <= 0 and b > 0 else np.inf if cc <= 0 or disc <= 0 or b <= 0 else \
                    (b - np.sqrt(disc)) / max(a, 1e-12)
                danger = max(danger, min(max((cfg.robot_horizon - t) / cfg.robot_horizon, 0.0), 1.0))
            cost = np.sum((c - v_pref * unit) ** 2) / cfg.robot_speed**2 + cfg.robot_ttc_weight * danger**2
            if cost < best_cost:
                best, best_cost = c, cost
        acc = (best - vel[e, 0]) / cfg.robot_relax
        n = float(np.hypot(*acc))
        out[e] = acc * cfg.robot_max_accel / n if n > cfg.robot_max_accel else acc
    return out


def test_vectorised_controller_equals_the_loop_reference() -> None:
    from mergekit_dpt.motion.data.robot import robot_acceleration

    cfg = sim_preset("robot-ttc")
    rng = np.random.default_rng(5)
    pos = rng.uniform(-3, 3, (12, 7, 2))  # crowded: most candidates see a person inside the horizon
    vel = rng.normal(0, 0.8, (12, 7, 2))
    goal = rng.uniform(-8, 8, (12, 2))
    got = robot_acceleration(cfg, pos, vel, goal)
    np.testing.assert_allclose(got, _acceleration_by_loop(cfg, pos, vel, goal), rtol=1e-9, atol=1e-12)
    assert np.abs(got).max() > 0.1  # the state was not trivial
