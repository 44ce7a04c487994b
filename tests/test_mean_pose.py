"""The chance-level baseline: the mean contemporary camera, exactly."""

import numpy as np
import pytest

from baselines.mean_pose import chordal_mean_rotation, mean_pose
from histscene.errors import HistsceneError
from histscene.geometry import Pose


def _rz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def test_mean_pose_is_the_mean_centre_and_the_rotation_halfway():
    base = np.diag([1.0, -1.0, -1.0])  # a camera looking down
    poses = [Pose.from_centre(_rz(a) @ base, c) for a, c in ((-30, [2, 0, 1]), (30, [0, 4, 3]), (0, [4, 2, 2]))]
    m = mean_pose(poses)
    assert np.allclose(m.centre, [2, 2, 2])
    assert np.allclose(m.rotation, base)  # symmetric about 0 degrees
    assert np.allclose(m.rotation @ m.rotation.T, np.eye(3)) and np.isclose(np.linalg.det(m.rotation), 1.0)
    # two rotations: the chordal mean of rotations about one axis is the one halfway between
    assert np.allclose(chordal_mean_rotation(np.stack([_rz(10), _rz(70)])), _rz(40))


def test_mean_pose_of_no_camera_is_an_error():
    with pytest.raises(HistsceneError, match="no posed contemporary camera"):
        mean_pose([])


def test_the_chance_references_of_bench_chance():
    """A random side at the true distance r: a mean error of 4 r / pi; the radius and azimuth parts exactly."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "bench_chance", Path(__file__).parents[1] / "benchmark" / "bench_chance.py"
    )
    bc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bc)
    middle = np.array([1.0, 2.0, 0.0])
    truths = middle + np.array([[10.0, 0, 5], [0, -20.0, 3]])
    assert np.isclose(bc.random_azimuth_mte(truths, middle, n=3600), 4 * 15 / np.pi, rtol=1e-5)
    preds = middle + np.array([[0.0, 5, 0], [0, -40.0, 9]])  # 90 deg round, half as far; on the spot, twice as far
    parts = bc.horizontal_parts(preds, truths, middle)
    assert np.isclose(parts["radius_m"], 22.5) and np.isclose(parts["true_radius_m"], 15.0)
    assert np.isclose(parts["azimuth_error_deg"], 45.0)
