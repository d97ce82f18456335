from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mergekit_dpt.errors import DataError
from mergekit_dpt.motion.data.samples import MotionLoader
from mergekit_dpt.motion.data.spec import load_splits, parse_data_spec


def test_synthetic_specs() -> None:
    assert parse_data_spec("synthetic").n == 10_000
    assert parse_data_spec("synthetic:500").n == 500
    spec = parse_data_spec("synthetic:n=300,peds=4,walls=0,seed=3", max_neighbours=2)
    assert (spec.n, spec.peds, spec.walls, spec.seed, spec.max_neighbours) == (300, 4, False, 3, 2)
    assert spec.cues == ()
    with pytest.raises(DataError, match="known"):
        parse_data_spec("synthetic:density=3")
    with pytest.raises(DataError, match="unknown data spec"):
        parse_data_spec("carla:/tmp")
    with pytest.raises(DataError, match="needs a path"):
        parse_data_spec("jrdb")


def test_synthetic_splits_come_from_separate_episodes_and_are_cached(tmp_path: Path) -> None:
    spec = parse_data_spec("synthetic:200", max_neighbours=4)
    splits = load_splits(spec, tmp_path)
    assert [len(splits[s]) for s in ("train", "val", "test")] == [160, 20, 20]
    assert not np.allclose(splits["val"].origin[:5], splits["train"].origin[:5])
    files = sorted(tmp_path.glob("*.npz"))
    assert len(files) == 3
    again = load_splits(spec, tmp_path)
    np.testing.assert_array_equal(again["train"].traj, splits["train"].traj)
    load_splits(parse_data_spec("synthetic:200", max_neighbours=5), tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 6  # another option, another cache entry


def test_loader_is_seeded_trims_padding_and_rotates_rigidly() -> None:
    samples = load_splits(parse_data_spec("synthetic:200"))["train"]
    a = [b.traj for b in MotionLoader(samples, 32, shuffle=True, rotate=True, seed=1)]
    b = [b.traj for b in MotionLoader(samples, 32, shuffle=True, rotate=True, seed=1)]
    assert all((x == y).all() for x, y in zip(a, b))
    plain = MotionLoader(samples, 32)
    first = next(iter(plain))
    assert first.traj.shape[1] == int(samples.valid[:32, :, 8].sum(axis=1).max())
    loader = MotionLoader(samples, 32, rotate=True, seed=0)
    rotated = next(iter(loader))
    d0 = np.linalg.norm(first.traj.numpy()[:, :1] - first.traj.numpy(), axis=-1)
    d1 = np.linalg.norm(rotated.traj.numpy()[:, :1] - rotated.traj.numpy(), axis=-1)
    np.testing.assert_allclose(d0, d1, atol=1e-4)
    assert not np.allclose(first.traj.numpy(), rotated.traj.numpy())
    loader.set_epoch(1)
    assert not (next(iter(loader)).traj == rotated.traj).all()


def test_synthetic_simulator_preset_option() -> None:
    from mergekit_dpt.motion.data.spec import DataSpec, sim_config

    assert parse_data_spec("synthetic").sim == "social"  # the behaviour before the robot preset
    spec = parse_data_spec("synthetic:n=300,peds=4,sim=robot")
    assert spec.describe() == "synthetic:n=300,peds=4,walls=1,seed=0,sim=robot"
    assert DataSpec.from_dict(spec.to_dict()) == spec
    cfg = sim_config(spec)
    assert (cfg.robot_policy, cfg.n_pedestrians, cfg.walls) == ("route", 4, True)
    assert sim_config(parse_data_spec("synthetic:n=300,sim=robot-ttc")).robot_policy == "ttc"
    assert "sim=" not in parse_data_spec("synthetic:300").describe()
    with pytest.raises(DataError, match="sim='teleport'"):
        parse_data_spec("synthetic:sim=teleport")
    with pytest.raises(DataError, match="no simulator preset"):
        DataSpec.from_dict({"kind": "synthetic", "sim": "teleport"})
