"""The joint bundle adjustment of a historic sub-model attached to the contemporary model.

Free: every photo's pose (rotation, translation), focal length and principal point (the latter held near its
start by a Gaussian prior, as in :mod:`histscene.build.refine`) and the sub-model's own points. Fixed: the
contemporary model's points (and so its frames, which appear in no residual). Residuals: the reprojections of
the photos' observations of sub-model points (historic–historic tracks) and of contemporary points
(cross-temporal correspondences), a Huber loss on each, in photo pixels.

The covariance of the photos' parameters is the Gauss–Newton one of the same problem with the points eliminated
(Schur complement): the reprojection rows scaled by the robust residual variance of the inliers, the prior rows
in units of their own σ. With the contemporary points fixed there is no gauge freedom, so it is the marginal
covariance of each photo in the frame of the model (metres in ENU when metric).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial.transform import Rotation

from histscene.geometry import Pose

N_CAM = 9  # per photo: rotation vector (relative to its start), translation, f, cx, cy


@dataclass(frozen=True)
class Observations:
    """Image observations: photo index (K,); point: (K,) indices into the free points or (K, 3) fixed positions;
    uv (K, 2) px."""

    cam: np.ndarray
    point: np.ndarray
    uv: np.ndarray


@dataclass(frozen=True)
class Adjusted:
    """The adjustment's result; poses cam_from_world in the model's frame."""

    poses: list[Pose]
    intrinsics: np.ndarray  # (C, 3) f, cx, cy px
    points: np.ndarray  # (P, 3) the free points after the adjustment
    params: np.ndarray  # (C, 9) rotation vector about ``start_rotations`` (zero at the solution), t, f, cx, cy
    start_rotations: np.ndarray  # (C, 3, 3) the rotations the covariance's rotation vectors perturb
    covariance: np.ndarray  # (C, 9, 9) marginal covariance of each photo's params
    free_error_px: np.ndarray  # (K,) reprojection error of each free observation
    fixed_error_px: np.ndarray  # (L,) reprojection error of each fixed observation
    cost: float  # final robust cost (Huber, px²)
    iterations: int  # Levenberg–Marquardt iterations


def _skew(v: np.ndarray) -> np.ndarray:
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return out


def _linearise(rot, trans, intr, cam, xyz, uv):
    """Residuals (K, 2) px, Jacobians by photo params (K, 2, 9) and by point (K, 2, 3), in-front mask (K,).

    The rotation is perturbed on the left, ``exp(ω) R``; the photo's params are (ω, t, f, cx, cy).
    """
    rx = np.einsum("kij,kj->ki", rot[cam], xyz)
    pc = rx + trans[cam]
    front = pc[:, 2] > 1e-9
    z = np.where(front, pc[:, 2], 1e-9)
    f = intr[cam, 0]
    xn, yn = pc[:, 0] / z, pc[:, 1] / z
    res = np.c_[f * xn + intr[cam, 1], f * yn + intr[cam, 2]] - uv
    d_pc = np.zeros((len(cam), 2, 3))
    d_pc[:, 0, 0] = d_pc[:, 1, 1] = f / z
    d_pc[:, 0, 2], d_pc[:, 1, 2] = -f * xn / z, -f * yn / z
    jc = np.zeros((len(cam), 2, N_CAM))
    jc[:, :, 0:3] = d_pc @ -_skew(rx)
    jc[:, :, 3:6] = d_pc
    jc[:, 0, 6], jc[:, 1, 6] = xn, yn
    jc[:, 0, 7] = jc[:, 1, 8] = 1.0
    return res, jc, d_pc @ rot[cam], front


def _huber(err: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-observation Huber cost and IRLS weight of reprojection errors (px)."""
    big = err > delta
    cost = np.where(big, delta * (err - 0.5 * delta), 0.5 * err**2)
    return cost, np.where(big, delta / np.maximum(err, 1e-12), 1.0)


class _Problem:
    """The adjustment's state and its normal equations (photos' blocks, points eliminated)."""

    def __init__(self, free, fixed_xyz, fixed, pp_sigma, pp_centre, loss_px):
        self.free, self.fixed, self.fixed_xyz = free, fixed, fixed_xyz
        self.pp_w = 1.0 / np.asarray(pp_sigma, float) ** 2
        self.pp_centre, self.loss = np.asarray(pp_centre, float), loss_px

    def errors(self, rot, trans, intr, pts):
        e = []
        for obs, xyz in ((self.free, pts[self.free.point]), (self.fixed, self.fixed_xyz)):
            res, _, _, front = _linearise(rot, trans, intr, obs.cam, xyz, obs.uv)
            e.append(np.where(front, np.linalg.norm(res, axis=1), np.inf))
        return e

    def cost(self, rot, trans, intr, pts) -> float:
        e = np.concatenate(self.errors(rot, trans, intr, pts))
        if not np.isfinite(e).all():
            return np.inf
        prior = 0.5 * (self.pp_w[:, None] * (intr[:, 1:3] - self.pp_centre) ** 2).sum()
        return float(_huber(e, self.loss)[0].sum() + prior)

    def normal(self, rot, trans, intr, pts, *, robust: bool = True):
        """(A (C, 9, 9), g_c (C, 9), D (P, 3, 3), g_p (P, 3), B sparse (9C, 3P)) of the reprojection rows."""
        n_c, n_p = len(rot), len(pts)
        a, g_c = np.zeros((n_c, N_CAM, N_CAM)), np.zeros((n_c, N_CAM))
        d, g_p = np.zeros((n_p, 3, 3)), np.zeros((n_p, 3))
        blocks, bi, bj = [], [], []
        for obs, xyz, is_free in ((self.free, pts[self.free.point], True), (self.fixed, self.fixed_xyz, False)):
            if len(obs.cam) == 0:
                continue
            res, jc, jp, _ = _linearise(rot, trans, intr, obs.cam, xyz, obs.uv)
            w = _huber(np.linalg.norm(res, axis=1), self.loss)[1] if robust else np.ones(len(res))
            wjc = w[:, None, None] * jc
            np.add.at(a, obs.cam, np.einsum("kri,krj->kij", wjc, jc))
            np.add.at(g_c, obs.cam, np.einsum("kri,kr->ki", wjc, res))
            if is_free:
                wjp = w[:, None, None] * jp
                np.add.at(d, obs.point, np.einsum("kri,krj->kij", wjp, jp))
                np.add.at(g_p, obs.point, np.einsum("kri,kr->ki", wjp, res))
                blocks.append(np.einsum("kri,krj->kij", wjc, jp))
                bi.append(np.repeat(N_CAM * obs.cam[:, None] + np.arange(N_CAM), 3, axis=1).reshape(-1, N_CAM, 3))
                bj.append(np.tile(3 * obs.point[:, None] + np.arange(3), N_CAM).reshape(-1, N_CAM, 3))
        if blocks:
            blocks, bi, bj = (np.concatenate(x).ravel() for x in (blocks, bi, bj))
        else:
            blocks, bi, bj = np.zeros(0), np.zeros(0, int), np.zeros(0, int)
        b = sp.csr_matrix((blocks, (bi, bj)), shape=(N_CAM * n_c, 3 * n_p))
        return a, g_c, d, g_p, b

    def prior(self, intr):
        """The principal-point prior's (A (C, 9, 9), g (C, 9))."""
        a, g = np.zeros((len(intr), N_CAM, N_CAM)), np.zeros((len(intr), N_CAM))
        a[:, 7, 7] = a[:, 8, 8] = self.pp_w
        g[:, 7:9] = self.pp_w[:, None] * (intr[:, 1:3] - self.pp_centre)
        return a, g


def _schur(a, d, b):
    """The reduced camera matrix S = A - B D⁻¹ Bᵀ (dense 9C × 9C) and D⁻¹ as a sparse block matrix."""
    n_c, n_p = len(a), len(d)
    full = np.zeros((N_CAM * n_c, N_CAM * n_c))
    for c in range(n_c):
        full[N_CAM * c : N_CAM * (c + 1), N_CAM * c : N_CAM * (c + 1)] = a[c]
    if n_p == 0:
        return full, sp.csr_matrix((0, 0))
    inv = np.linalg.pinv(d + 1e-9 * np.eye(3))
    d_inv = sp.bsr_matrix((inv, np.arange(n_p), np.arange(n_p + 1)), shape=(3 * n_p, 3 * n_p)).tocsr()
    return full - (b @ d_inv @ b.T).toarray(), d_inv


def adjust(
    poses: list[Pose],
    intrinsics: np.ndarray,
    points: np.ndarray,
    free: Observations,
    fixed: Observations,
    *,
    pp_sigma_px: np.ndarray,
    pp_centre: np.ndarray,
    loss_px: float,
    max_iterations: int = 50,
) -> Adjusted:
    """Bundle adjustment of photos (poses, (C, 3) f/cx/cy) and free points (P, 3) against fixed points.

    ``free.point``: indices into ``points``; ``fixed.point``: (L, 3) positions of contemporary points.
    ``pp_sigma_px`` (C,) one-σ prior of each principal point around ``pp_centre`` (C, 2). Levenberg–Marquardt
    on the Huber cost (iteratively reweighted), the points eliminated by the Schur complement.
    """
    n_c, n_p = len(poses), len(points)
    rot = np.stack([p.rotation for p in poses]).astype(float)
    trans = np.stack([p.translation for p in poses]).astype(float)
    intr = np.asarray(intrinsics, float).copy()
    pts = np.asarray(points, float).reshape(n_p, 3).copy()
    fixed_xyz = np.asarray(fixed.point, float).reshape(-1, 3)
    prob = _Problem(free, fixed_xyz, fixed, pp_sigma_px, pp_centre, loss_px)
    cost, lam, done = prob.cost(rot, trans, intr, pts), 1e-3, 0
    for _ in range(max_iterations):
        done += 1
        a, g_c, d, g_p, b = prob.normal(rot, trans, intr, pts)
        pa, pg = prob.prior(intr)
        a, g_c = a + pa, g_c + pg
        improved = False
        for _ in range(10):
            ad = a + lam * np.einsum("kii->ki", a)[:, :, None] * np.eye(N_CAM)
            dd = d + lam * np.einsum("kii->ki", d)[:, :, None] * np.eye(3)
            s, d_inv = _schur(ad, dd, b)
            rhs = -(g_c.ravel() - (b @ (d_inv @ g_p.ravel()) if n_p else 0.0))
            try:
                dc = np.linalg.solve(s + 1e-12 * np.eye(len(s)), rhs)
            except np.linalg.LinAlgError:
                dc = np.linalg.lstsq(s, rhs, rcond=None)[0]
            dp = -(d_inv @ (g_p.ravel() + b.T @ dc)) if n_p else np.zeros(0)
            dc = dc.reshape(n_c, N_CAM)
            n_rot = Rotation.from_rotvec(dc[:, :3]).as_matrix().reshape(n_c, 3, 3) @ rot
            n_trans, n_intr, n_pts = trans + dc[:, 3:6], intr + dc[:, 6:9], pts + dp.reshape(n_p, 3)
            new = prob.cost(n_rot, n_trans, n_intr, n_pts)
            if new < cost:
                improved = True
                rel = (cost - new) / max(cost, 1e-12)
                rot, trans, intr, pts, cost = n_rot, n_trans, n_intr, n_pts, new
                lam = max(lam / 3.0, 1e-9)
                break
            lam *= 4.0
        if not improved or rel < 1e-9:
            break
    e_free, e_fixed = prob.errors(rot, trans, intr, pts)
    cov = _camera_covariance(prob, rot, trans, intr, pts, np.r_[e_free, e_fixed])
    return Adjusted(
        poses=[Pose(rot[i], trans[i].copy()) for i in range(n_c)], intrinsics=intr, points=pts,
        params=np.c_[np.zeros((n_c, 3)), trans, intr], start_rotations=rot, covariance=cov,
        free_error_px=e_free, fixed_error_px=e_fixed, cost=cost, iterations=done,
    )  # fmt: skip


def _camera_covariance(prob: _Problem, rot, trans, intr, pts, err_px: np.ndarray) -> np.ndarray:
    """(C, 9, 9) marginal covariance of each photo's parameters, the points eliminated (Schur complement).

    Gauss–Newton at the solution with the robust weights: the reprojection rows scaled by the residual variance
    of the inliers (within 3 × the loss scale), the principal-point prior rows at their own σ.
    """
    n_c, n_p = len(rot), len(pts)
    inl = err_px < 3 * prob.loss
    dof = max(2 * int(inl.sum()) - (N_CAM * n_c + 3 * n_p), 1)
    s2 = max(float((err_px[inl] ** 2).sum() / dof) if inl.any() else 1.0, 1e-6)
    a, _, d, _, b = prob.normal(rot, trans, intr, pts)
    s, _ = _schur(a, d, b)
    pa, _ = prob.prior(intr)
    s = s / s2
    for c in range(n_c):
        s[N_CAM * c : N_CAM * (c + 1), N_CAM * c : N_CAM * (c + 1)] += pa[c]
    try:
        cov = np.linalg.inv(s)
    except np.linalg.LinAlgError:
        cov = np.full_like(s, np.inf)
    return np.stack([cov[N_CAM * i : N_CAM * (i + 1), N_CAM * i : N_CAM * (i + 1)] for i in range(n_c)])
