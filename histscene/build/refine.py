"""Joint refinement of a PnP pose with focal length and principal point, and the pose's uncertainty.

Archival prints are usually cropped, so their principal point is not at the image centre; fixing it there
(as PnP with an unknown focal length does) tilts the estimated rotation by about atan(offset / f) — one to
four degrees for typical crops. After PnP-RANSAC, the inliers are refined here with a robust least-squares
over (rotation, translation, f, cx, cy), the principal point held near the centre by a weak Gaussian prior
(``pp_prior_frac`` × the image size, one sigma) so it moves only where the data support it.

The Gauss-Newton covariance of the same problem gives the uncertainty of the camera centre (metres, in the
model's frame) and of the rotation (degrees): the acceptance rule refuses poses that the correspondences do
not pin down (typically distant views, where focal length and distance trade off).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from histscene.geometry import Pose


def pnp_unknown_focal(
    pts2d: np.ndarray,
    pts3d: np.ndarray,
    w: int,
    h: int,
    *,
    focal_px: float,
    max_error_px: float,
    seed: int,
    max_trials: int,
) -> tuple[Pose, float, np.ndarray] | None:
    """PnP-RANSAC with unknown focal length (SIMPLE_PINHOLE, principal point at the centre, starting from
    ``focal_px``), seeded, then pycolmap's refinement: (cam_from_world, focal px, inlier mask (K,)) or None."""
    camera = pycolmap.Camera.create_from_model_name(0, "SIMPLE_PINHOLE", focal_px, w, h)
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.estimate_focal_length = True
    est.ransac.max_error = max_error_px
    est.ransac.random_seed = seed
    est.ransac.max_num_trials = max_trials
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = True
    out = pycolmap.estimate_and_refine_absolute_pose(pts2d, pts3d, camera, est, ref)
    if out is None:
        return None
    r = out["cam_from_world"]
    pose = Pose(np.asarray(r.rotation.matrix()), np.asarray(r.translation))
    return pose, float(camera.focal_length), np.asarray(out["inlier_mask"], bool)


@dataclass(frozen=True)
class Refined:
    pose: Pose  # cam_from_world
    focal_px: float
    cx: float
    cy: float
    residuals_px: np.ndarray  # (N,) reprojection error of each correspondence after refinement
    centre_std_m: float  # largest standard deviation of the camera centre (model units: metres in ENU)
    rotation_std_deg: float  # largest standard deviation of the rotation
    focal_std_px: float = float("nan")  # standard deviation of the focal length, px


def _project(params: np.ndarray, r0: np.ndarray, pts3d: np.ndarray) -> np.ndarray:
    rot = Rotation.from_rotvec(params[:3]).as_matrix() @ r0
    cam = pts3d @ rot.T + params[3:6]
    z = np.where(np.abs(cam[:, 2]) < 1e-9, 1e-9, cam[:, 2])
    return params[6] * cam[:, :2] / z[:, None] + params[7:9]


def refine_pose_intrinsics(
    pts2d: np.ndarray,
    pts3d: np.ndarray,
    pose: Pose,
    focal_px: float,
    width: int,
    height: int,
    *,
    pp_prior_frac: float = 0.05,
    loss_scale_px: float = 2.0,
) -> Refined:
    """Refine (pose, f, cx, cy) on inlier correspondences pts2d (N, 2) px and pts3d (N, 3)."""
    pts2d = np.asarray(pts2d, float)
    pts3d = np.asarray(pts3d, float)
    centre = np.array([width / 2.0, height / 2.0])
    sigma_pp = pp_prior_frac * max(width, height)
    x0 = np.r_[np.zeros(3), pose.translation, focal_px, centre]

    def residuals(p):
        r = (_project(p, pose.rotation, pts3d) - pts2d).ravel()
        prior = (p[7:9] - centre) / sigma_pp  # in units of one "pixel sigma"
        return np.r_[r, prior]

    sol = least_squares(residuals, x0, loss="huber", f_scale=loss_scale_px, x_scale="jac", max_nfev=200)
    p = sol.x
    rot = Rotation.from_rotvec(p[:3]).as_matrix() @ pose.rotation
    refined = Pose(rot, p[3:6].copy())
    res = np.linalg.norm((_project(p, pose.rotation, pts3d) - pts2d), axis=1)

    # Gauss-Newton covariance: the reprojection rows scaled by the robust residual variance of the inliers (px²),
    # the principal-point prior rows as they are (already in units of their own sigma)
    jac = sol.jac
    n = 2 * len(pts2d)
    dof = max(n - 9, 1)
    inl = res < 3 * loss_scale_px
    s2 = float((res[inl] ** 2).sum() / max(2 * inl.sum() - 9, 1)) if inl.any() else float((res**2).sum() / dof)
    try:
        cov = np.linalg.inv(jac[:n].T @ jac[:n] / max(s2, 1e-6) + jac[n:].T @ jac[n:])
    except np.linalg.LinAlgError:
        cov = np.full((9, 9), np.inf)

    centre_std, rot_std, focal_std = pose_std(cov, p, pose.rotation)
    return Refined(refined, float(p[6]), float(p[7]), float(p[8]), res, centre_std, rot_std, focal_std)


def pose_std(cov: np.ndarray, p: np.ndarray, r0: np.ndarray) -> tuple[float, float, float]:
    """(centre σ, rotation σ in degrees, focal σ in px) from the covariance (9, 9) of (rotvec, t, f, cx, cy).

    ``p`` (9,) the parameters at the solution, the rotation ``Rotation.from_rotvec(p[:3]) @ r0``; each σ is the
    largest standard deviation over its axes (centre: model units, metres in ENU); inf where the covariance is not
    finite.
    """

    def centre_of(q):  # camera centre C = -R^T t as a function of (rotvec, t): numerical Jacobian
        r = Rotation.from_rotvec(q[:3]).as_matrix() @ r0
        return -r.T @ q[3:6]

    d = np.zeros((3, 9))
    c0 = centre_of(p)
    for i in range(6):
        h = 1e-6 * max(1.0, abs(p[i]))
        q = p.copy()
        q[i] += h
        d[:, i] = (centre_of(q) - c0) / h
    cov_c = d @ cov @ d.T
    centre_std = float(np.sqrt(max(np.linalg.eigvalsh(cov_c).max(), 0.0))) if np.isfinite(cov_c).all() else np.inf
    rot_cov = cov[:3, :3]
    rot_std = (
        float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(rot_cov).max(), 0.0))))
        if np.isfinite(rot_cov).all()
        else np.inf
    )
    focal_std = float(np.sqrt(max(cov[6, 6], 0.0))) if np.isfinite(cov[6, 6]) else np.inf
    return centre_std, rot_std, focal_std
