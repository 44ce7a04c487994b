"""Poses, Sim3 and geodesy: hand-checked values and round trips."""

import numpy as np
import pytest

from histscene.geometry import (
    Pose,
    Sim3,
    enu_to_geodetic,
    geodetic_to_ecef,
    geodetic_to_enu,
    look_at_cam_from_world,
    matrix_to_quat_wxyz,
    quat_wxyz_to_matrix,
    ransac_sim3,
    rotation_angle_deg,
    rotation_between,
    umeyama,
    up_from_cameras,
)


def random_rotation(rng):
    q = rng.normal(size=4)
    return quat_wxyz_to_matrix(q / np.linalg.norm(q))


def test_quaternion_hand_values():
    # 90° about z: (w, x, y, z) = (cos 45°, 0, 0, sin 45°) maps x to y
    r = quat_wxyz_to_matrix([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(matrix_to_quat_wxyz(np.eye(3)), [1, 0, 0, 0])


def test_quaternion_round_trip_all_branches():
    rng = np.random.default_rng(0)
    mats = [random_rotation(rng) for _ in range(200)]
    mats += [np.diag([1, -1, -1.0]), np.diag([-1, 1, -1.0]), np.diag([-1, -1, 1.0])]  # trace -1 cases
    for r in mats:
        q = matrix_to_quat_wxyz(r)
        assert q[0] >= 0
        np.testing.assert_allclose(quat_wxyz_to_matrix(q), r, atol=1e-10)


def test_centre_and_inverse():
    rng = np.random.default_rng(1)
    r = random_rotation(rng)
    c = np.array([3.0, -2.0, 1.5])
    pose = Pose.from_centre(r, c)
    np.testing.assert_allclose(pose.centre, c)
    np.testing.assert_allclose(pose.translation, -r @ c)
    # the centre maps to the camera origin
    np.testing.assert_allclose(pose.transform(c[None])[0], 0, atol=1e-12)
    np.testing.assert_allclose(Pose.from_qt(pose.qvec_wxyz, pose.translation).matrix(), pose.matrix(), atol=1e-12)
    np.testing.assert_allclose(pose.inverse().matrix() @ pose.matrix(), np.eye(4), atol=1e-12)


def test_look_at_is_upright_opencv():
    pose = look_at_cam_from_world([10.0, 0.0, 1.6], [0.0, 0.0, 1.6])
    # forward (+z cam) points to -x world; image down (+y cam) is world -z; no roll
    np.testing.assert_allclose(pose.optical_axis, [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(pose.rotation[1], [0, 0, -1], atol=1e-12)
    assert abs(pose.rotation[0, 2]) < 1e-12


def test_rotation_angle():
    r = quat_wxyz_to_matrix([np.cos(np.radians(15)), np.sin(np.radians(15)), 0, 0])  # 30° about x
    assert rotation_angle_deg(r, np.eye(3)) == pytest.approx(30.0)
    assert rotation_angle_deg(np.eye(3), np.eye(3)) == pytest.approx(0.0, abs=1e-6)


def test_umeyama_recovers_known_sim3():
    rng = np.random.default_rng(2)
    true = Sim3(2.5, random_rotation(rng), np.array([10.0, -4.0, 2.0]))
    src = rng.normal(size=(50, 3)) * 5
    est = umeyama(src, true.apply(src))
    assert est.scale == pytest.approx(2.5)
    np.testing.assert_allclose(est.rotation, true.rotation, atol=1e-10)
    np.testing.assert_allclose(est.translation, true.translation, atol=1e-9)
    np.testing.assert_allclose(est.inverse().apply(true.apply(src)), src, atol=1e-9)


def test_ransac_sim3_ignores_outliers():
    rng = np.random.default_rng(3)
    true = Sim3(0.7, random_rotation(rng), np.array([1.0, 2.0, 3.0]))
    src = rng.normal(size=(60, 3)) * 10
    dst = true.apply(src) + rng.normal(scale=0.05, size=(60, 3))
    dst[:15] += rng.normal(scale=30, size=(15, 3))  # 25 % gross outliers
    est, inliers = ransac_sim3(src, dst, inlier_threshold=0.5, seed=0)
    assert inliers[15:].all() and not inliers[:15].any()
    assert est.scale == pytest.approx(0.7, rel=1e-2)
    assert rotation_angle_deg(est.rotation, true.rotation) < 0.5


def test_sim3_transform_pose_keeps_camera():
    rng = np.random.default_rng(4)
    sim = Sim3(3.0, random_rotation(rng), np.array([5.0, 0.0, -1.0]))
    pose = Pose.from_centre(random_rotation(rng), np.array([1.0, 2.0, 3.0]))
    point = np.array([[4.0, -1.0, 7.0]])
    moved = sim.transform_pose(pose)
    # the same world point, expressed in the new frame, projects along the same camera ray
    a = pose.transform(point)[0]
    b = moved.transform(sim.apply(point))[0]
    np.testing.assert_allclose(b, 3.0 * a, atol=1e-9)


def test_geodetic_hand_values_and_round_trip():
    # the equator / prime meridian at sea level is (a, 0, 0) in ECEF
    np.testing.assert_allclose(geodetic_to_ecef(0.0, 0.0, 0.0), [6378137.0, 0, 0], atol=1e-6)
    origin = (46.5197, 6.6323, 495.0)
    np.testing.assert_allclose(geodetic_to_enu(*origin, origin), 0, atol=1e-6)
    # one arc-second of latitude is about 30.9 m north here
    north = geodetic_to_enu(origin[0] + 1 / 3600, origin[1], origin[2], origin)
    assert north[1] == pytest.approx(30.88, abs=0.05) and abs(north[0]) < 1e-6
    east = geodetic_to_enu(origin[0], origin[1] + 1 / 3600, origin[2], origin)
    # east: (N + h) cos φ dλ with the prime-vertical radius N = a / sqrt(1 - e² sin² φ) times one arc-second in radians
    e2 = 6.69437999014e-3
    n = 6378137.0 / np.sqrt(1 - e2 * np.sin(np.radians(origin[0])) ** 2)
    assert east[0] == pytest.approx((n + origin[2]) * np.cos(np.radians(origin[0])) * np.radians(1 / 3600), rel=1e-6)
    pts = np.array([[120.0, -45.0, 12.0], [-800.0, 300.0, -3.0]])
    np.testing.assert_allclose(geodetic_to_enu(*enu_to_geodetic(pts, origin).T, origin), pts, atol=1e-6)


def test_up_from_upright_cameras():
    rng = np.random.default_rng(5)
    tilt = random_rotation(rng)  # the unknown model frame
    rots = []
    for yaw in rng.uniform(0, 2 * np.pi, 30):
        pitch = rng.uniform(-0.3, 0.3)
        target = np.array([np.cos(yaw), np.sin(yaw), np.tan(pitch)])
        rots.append(look_at_cam_from_world(np.zeros(3), target).rotation @ tilt.T)
    up, resid = up_from_cameras(np.array(rots))
    np.testing.assert_allclose(up, tilt @ [0, 0, 1], atol=1e-9)
    assert resid < 1e-9
    np.testing.assert_allclose(rotation_between(up, [0, 0, 1]) @ up, [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(rotation_between([0, 0, -1.0], [0, 0, 1]) @ [0, 0, -1.0], [0, 0, 1], atol=1e-12)
