from __future__ import annotations

import numpy as np
import pytest

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.motion.data.simulator import CrowdSimConfig, simulate, simulate_samples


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
