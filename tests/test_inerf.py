"""iNeRF refinement: the SE(3) exponential against closed forms, recovery of a known perturbation on the tiny
demo's neural scene, and the start-pose check."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from histscene.errors import HistsceneError
from histscene.geometry import Pose, rotation_angle_deg
from histscene.localise.inerf import apply_twist, check_start, get_preset, refine, se3_exp


def _left_jacobian(omega):
    """V = sum_k W^k / (k + 1)! by the series (independent of the closed form)."""
    w = np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]])
    v, term = np.zeros((3, 3)), np.eye(3)
    for k in range(40):
        v += term
        term = term @ w / (k + 2)
    return v


@pytest.mark.parametrize("angle", [0.0, 1e-6, 1e-3, 0.5, 2.0, 3.1])
def test_se3_exp_matches_rodrigues_and_series(angle):
    rng = np.random.default_rng(int(angle * 1000) + 1)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    rho = rng.normal(size=3)
    xi = np.concatenate([rho, axis * angle])
    t = se3_exp(torch.tensor(xi, dtype=torch.float64)).numpy()
    assert np.allclose(t[:3, :3], Rotation.from_rotvec(axis * angle).as_matrix(), atol=1e-12)
    assert np.allclose(t[:3, 3], _left_jacobian(axis * angle) @ rho, atol=1e-10)
    assert np.allclose(t[3], [0, 0, 0, 1])
    assert np.isclose(rotation_angle_deg(t[:3, :3], np.eye(3)), np.degrees(angle), atol=1e-6)


def test_se3_exp_gradient_is_finite_at_zero():
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    se3_exp(xi).sum().backward()
    assert torch.isfinite(xi.grad).all()
    # d/d omega of exp at 0 is hat(.): finite differences agree
    eps = 1e-6
    e = torch.zeros(6, dtype=torch.float64)
    e[4] = eps
    num = (se3_exp(e) - se3_exp(-e)) / (2 * eps)
    assert np.allclose(num[:3, :3].numpy(), [[0, 0, 1], [0, 0, 0], [-1, 0, 0]], atol=1e-8)


def test_apply_twist_rotates_about_the_camera():
    pose = Pose.from_centre(Rotation.from_euler("z", 30, degrees=True).as_matrix(), [10.0, -4.0, 2.0])
    moved = apply_twist(pose, np.array([0, 0, 0, 0, 0, np.radians(5)]))
    assert np.allclose(moved.centre, pose.centre)
    assert np.isclose(rotation_angle_deg(moved.rotation, pose.rotation), 5.0)
    shifted = apply_twist(pose, np.array([0.3, 0, 0, 0, 0, 0]))
    assert np.allclose(shifted.centre - pose.centre, [0.3, 0, 0])


def _frame(scene):
    return next(f for f in scene.contemporary if f.cam_from_world is not None)


@pytest.mark.slow
def test_inerf_recovers_a_small_perturbation(tiny_neural):
    from histscene.data import Scene

    scene = Scene.open(tiny_neural.name, tiny_neural.dir.parent)
    renderer = scene.renderer(device="cpu")
    frame = _frame(scene)
    cfg = get_preset("tiny")
    w = cfg.max_side
    h = round(frame.height * w / frame.width)
    K = frame.intrinsics.K.copy()
    K[0] *= w / frame.width
    K[1] *= h / frame.height
    truth = frame.cam_from_world
    target = renderer.render(truth, K, w, h)["rgb"]  # the render at the true pose: a well-posed target
    rng = np.random.default_rng(3)
    axis = rng.normal(size=3)
    step = rng.normal(size=3)
    xi = np.concatenate([0.3 * step / np.linalg.norm(step), np.radians(2.0) * axis / np.linalg.norm(axis)])
    start = apply_twist(truth, xi)
    err0_m = np.linalg.norm(start.centre - truth.centre)
    err0_deg = rotation_angle_deg(start.rotation, truth.rotation)
    assert np.isclose(err0_m, 0.3, atol=0.01) and np.isclose(err0_deg, 2.0)  # |V rho| ~ |rho| at 2 deg
    res = refine(renderer, target, K, start, cfg)
    err_m = np.linalg.norm(res.pose.centre - truth.centre)
    err_deg = rotation_angle_deg(res.pose.rotation, truth.rotation)
    rec = res.record
    assert rec["loss_fell"] and rec["final_loss"] < 0.7 * rec["initial_loss"]
    assert "grey" in rec["compare"]
    assert rec["moved_m"] > 0 and rec["moved_deg"] > 0
    # the pose error falls substantially: rotation to under half its start, the centre closer than at the start
    assert err_deg < 0.5 * err0_deg and err_m < 0.8 * err0_m, (err_m, err_deg)


def test_start_check_is_isotropic_in_the_box_s_largest_side():
    # a landmark box 30 x 12 x 20 m: cameras stand 50 m off it along its thin axis (y), which the check accepts
    lo, hi = np.array([-15.0, -6.0, 0.0]), np.array([15.0, 6.0, 20.0])
    check_start(Pose.from_centre(np.eye(3), np.array([0.0, -50.0, 1.6])), lo, hi, 3.0)
    check_start(Pose.from_centre(np.eye(3), np.array([0.0, 0.0, 5.0])), lo, hi, 3.0)  # inside
    # 96 m from the box (> 3 x 30 m): refused, with the distance and the bound in the message
    with pytest.raises(HistsceneError, match=r"96.0 m outside the scene box .* \(90.0 m\)"):
        check_start(Pose.from_centre(np.eye(3), np.array([0.0, -102.0, 1.6])), lo, hi, 3.0)
    with pytest.raises(HistsceneError, match="outside the scene box"):
        check_start(Pose.from_centre(np.eye(3), np.array([np.nan, 0.0, 0.0])), lo, hi, 3.0)


@pytest.mark.slow
def test_inerf_refuses_a_start_outside_the_scene_box(tiny_neural):
    from histscene.data import Scene

    scene = Scene.open(tiny_neural.name, tiny_neural.dir.parent)
    renderer = scene.renderer(device="cpu")
    frame = _frame(scene)
    far = Pose.from_centre(frame.cam_from_world.rotation, frame.cam_from_world.centre + [1e4, 0, 0])
    image = np.zeros((60, 80, 3), np.uint8)
    with pytest.raises(HistsceneError, match="outside the scene box"):
        refine(renderer, image, frame.intrinsics.K, far, "tiny")
