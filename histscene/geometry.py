"""Poses, frames and transforms.

Conventions (see docs/CONTRACTS.md):
- ``cam_from_world``: COLMAP / OpenCV camera (x right, y down, z forward), maps world points into the camera.
- Quaternions are stored in the order **(w, x, y, z)**, unit norm, w >= 0 after canonicalisation.
- A camera centre is ``-R^T t``; translation errors are always distances between centres.
- ENU: local east-north-up frame in metres, tangent to the WGS84 ellipsoid at a geodetic origin.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

# WGS84 ellipsoid
_WGS84_A = 6378137.0
_WGS84_F = 1.0 / 298.257223563
_WGS84_E2 = _WGS84_F * (2.0 - _WGS84_F)


# --------------------------------------------------------------------------- rotations


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternion(s) (w, x, y, z), shape (..., 4), normalised, to rotation matrices (..., 3, 3) (scipy)."""
    q = np.asarray(q, dtype=np.float64)
    flat = Rotation.from_quat(q.reshape(-1, 4), scalar_first=True).as_matrix()
    return flat.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat_wxyz(r: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) to a unit quaternion (w, x, y, z) with w >= 0 (scipy)."""
    return Rotation.from_matrix(np.asarray(r, dtype=np.float64)).as_quat(canonical=True, scalar_first=True)


def rotation_angle_deg(r_a: np.ndarray, r_b: np.ndarray) -> np.ndarray:
    """Geodesic angle between rotations (..., 3, 3), in degrees, in [0, 180]."""
    rel = np.einsum("...ji,...jk->...ik", r_a, r_b)
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def look_at_cam_from_world(centre: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> Pose:
    """OpenCV camera at ``centre`` looking at ``target`` with image-up close to world ``up`` (no roll)."""
    centre = np.asarray(centre, float)
    f = np.asarray(target, float) - centre
    f /= np.linalg.norm(f)
    up = np.asarray(up, float)
    x = np.cross(f, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight up or down: pick any horizontal right axis
        x = np.cross(f, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    world_from_cam_r = np.stack([x, y, f], axis=1)
    return Pose.from_centre(world_from_cam_r.T, centre)


# --------------------------------------------------------------------------- poses


@dataclass(frozen=True)
class Pose:
    """A rigid ``cam_from_world`` transform: x_cam = R x_world + t (OpenCV camera axes)."""

    rotation: np.ndarray  # (3, 3) cam_from_world rotation
    translation: np.ndarray  # (3,) cam_from_world translation

    @classmethod
    def from_qt(cls, qvec_wxyz, tvec) -> Pose:
        return cls(quat_wxyz_to_matrix(np.asarray(qvec_wxyz, float)), np.asarray(tvec, float))

    @classmethod
    def from_centre(cls, cam_from_world_r: np.ndarray, centre: np.ndarray) -> Pose:
        r = np.asarray(cam_from_world_r, float)
        return cls(r, -r @ np.asarray(centre, float))

    @classmethod
    def from_matrix(cls, m: np.ndarray) -> Pose:
        m = np.asarray(m, float)
        return cls(m[:3, :3], m[:3, 3])

    @property
    def qvec_wxyz(self) -> np.ndarray:
        return matrix_to_quat_wxyz(self.rotation)

    @property
    def centre(self) -> np.ndarray:
        """Camera centre in the world frame: -R^T t."""
        return -self.rotation.T @ self.translation

    @property
    def optical_axis(self) -> np.ndarray:
        """Viewing direction (camera +z) in the world frame."""
        return self.rotation[2]

    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m

    def inverse(self) -> Pose:
        """world_from_cam as a Pose object (use with care: it is no longer cam_from_world)."""
        return Pose(self.rotation.T, self.centre)

    def transform(self, points_world: np.ndarray) -> np.ndarray:
        """World points (N, 3) into camera coordinates (N, 3)."""
        return np.asarray(points_world) @ self.rotation.T + self.translation

    def to_dict(self) -> dict:
        return {
            "convention": "cam_from_world, OpenCV axes, quaternion (w, x, y, z)",
            "qvec_wxyz": [float(v) for v in self.qvec_wxyz],
            "tvec": [float(v) for v in self.translation],
        }


# --------------------------------------------------------------------------- similarity transforms


@dataclass(frozen=True)
class Sim3:
    """``b_from_a``: x_b = s R x_a + t."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    @classmethod
    def identity(cls) -> Sim3:
        return cls(1.0, np.eye(3), np.zeros(3))

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points) @ self.rotation.T + self.translation

    def inverse(self) -> Sim3:
        rinv = self.rotation.T
        return Sim3(1.0 / self.scale, rinv, -(rinv @ self.translation) / self.scale)

    def transform_pose(self, cam_from_a: Pose) -> Pose:
        """cam_from_a -> cam_from_b (the camera is rigid; only the world frame changes)."""
        centre_b = self.apply(cam_from_a.centre[None])[0]
        r = cam_from_a.rotation @ self.rotation.T
        return Pose.from_centre(r, centre_b)

    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def to_dict(self) -> dict:
        return {
            "convention": "x_b = scale * R x_a + t",
            "scale": float(self.scale),
            "rotation": np.asarray(self.rotation).tolist(),
            "translation": np.asarray(self.translation).tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> Sim3:
        return cls(float(d["scale"]), np.array(d["rotation"], float), np.array(d["translation"], float))


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True, centred: bool = True) -> Sim3:
    """Least-squares similarity dst ≈ s R src + t (Umeyama 1991). src, dst: (N, 3), N >= 3.

    ``centred=False`` (with ``with_scale=False``): the rotation alone that best aligns direction vectors,
    dst ≈ R src (Kabsch / Wahba's problem, no translation; N >= 2 non-parallel vectors).
    """
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    need = 3 if centred or with_scale else 2
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < need:
        raise ValueError(f"umeyama needs two (N, 3) arrays with N >= {need}, got {src.shape} and {dst.shape}")
    mu_s, mu_d = (src.mean(0), dst.mean(0)) if centred else (np.zeros(3), np.zeros(3))
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src) if centred else xd.T @ xs
    u, d, vt = np.linalg.svd(cov)
    s_fix = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s_fix[2, 2] = -1
    r = u @ s_fix @ vt
    var_s = (xs**2).sum() / len(src) if centred else (xs**2).sum()
    scale = float(np.trace(np.diag(d) @ s_fix) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - scale * r @ mu_s
    return Sim3(scale, r, t)


def ransac_sim3(
    src: np.ndarray,
    dst: np.ndarray,
    *,
    inlier_threshold: float,
    iterations: int = 2000,
    seed: int = 0,
    min_inliers: int = 3,
) -> tuple[Sim3, np.ndarray]:
    """Robust Sim3 dst ≈ s R src + t with RANSAC on 3-point samples, refit on inliers.

    Returns the transform and a boolean inlier mask (residual < ``inlier_threshold``, in dst units).
    """
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    n = len(src)
    if n < 3:
        raise ValueError(f"need at least 3 correspondences for a Sim3, got {n}")
    rng = np.random.default_rng(seed)
    best_mask = np.zeros(n, bool)
    best_score = np.inf
    for _ in range(iterations):
        idx = rng.choice(n, 3, replace=False)
        if np.linalg.matrix_rank(src[idx] - src[idx].mean(0), tol=1e-9) < 2:
            continue
        model = umeyama(src[idx], dst[idx])
        res = np.linalg.norm(model.apply(src) - dst, axis=1)
        # MSAC score: truncated squared residuals, more stable than a plain inlier count
        score = np.minimum(res, inlier_threshold).__pow__(2).sum()
        if score < best_score:
            best_score, best_mask = score, res < inlier_threshold
    if best_mask.sum() < max(3, min_inliers):
        best_mask = np.ones(n, bool)
    model = umeyama(src[best_mask], dst[best_mask])
    for _ in range(3):  # refit until the inlier set settles
        mask = np.linalg.norm(model.apply(src) - dst, axis=1) < inlier_threshold
        if mask.sum() < 3 or np.array_equal(mask, best_mask):
            break
        best_mask = mask
        model = umeyama(src[best_mask], dst[best_mask])
    return model, best_mask


# --------------------------------------------------------------------------- geodesy


def geodetic_to_ecef(lat_deg, lon_deg, alt_m) -> np.ndarray:
    """WGS84 latitude/longitude (degrees) and ellipsoidal height (m) to ECEF metres, shape (..., 3)."""
    lat = np.radians(np.asarray(lat_deg, float))
    lon = np.radians(np.asarray(lon_deg, float))
    alt = np.asarray(alt_m, float)
    n = _WGS84_A / np.sqrt(1 - _WGS84_E2 * np.sin(lat) ** 2)
    x = (n + alt) * np.cos(lat) * np.cos(lon)
    y = (n + alt) * np.cos(lat) * np.sin(lon)
    z = (n * (1 - _WGS84_E2) + alt) * np.sin(lat)
    return np.stack([x, y, z], axis=-1)


def ecef_to_geodetic(xyz: np.ndarray) -> np.ndarray:
    """ECEF metres (..., 3) to (lat°, lon°, alt m) with Bowring's iteration (sub-mm near the surface)."""
    xyz = np.asarray(xyz, float)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1 - _WGS84_E2))
    for _ in range(6):
        n = _WGS84_A / np.sqrt(1 - _WGS84_E2 * np.sin(lat) ** 2)
        alt = p / np.cos(lat) - n
        lat = np.arctan2(z, p * (1 - _WGS84_E2 * n / (n + alt)))
    n = _WGS84_A / np.sqrt(1 - _WGS84_E2 * np.sin(lat) ** 2)
    alt = p / np.cos(lat) - n
    return np.stack([np.degrees(lat), np.degrees(lon), alt], axis=-1)


def _enu_rotation(lat0_deg: float, lon0_deg: float) -> np.ndarray:
    lat, lon = np.radians(lat0_deg), np.radians(lon0_deg)
    sl, cl, sp, cp = np.sin(lon), np.cos(lon), np.sin(lat), np.cos(lat)
    return np.array([[-sl, cl, 0.0], [-sp * cl, -sp * sl, cp], [cp * cl, cp * sl, sp]])


def geodetic_to_enu(lat_deg, lon_deg, alt_m, origin: tuple[float, float, float]) -> np.ndarray:
    """WGS84 (lat°, lon°, alt m) to ENU metres about ``origin`` = (lat0°, lon0°, alt0 m). Shape (..., 3)."""
    ecef = geodetic_to_ecef(lat_deg, lon_deg, alt_m)
    ecef0 = geodetic_to_ecef(*origin)
    return (ecef - ecef0) @ _enu_rotation(origin[0], origin[1]).T


def enu_to_geodetic(enu: np.ndarray, origin: tuple[float, float, float]) -> np.ndarray:
    """ENU metres (..., 3) about ``origin`` back to WGS84 (lat°, lon°, alt m)."""
    ecef = np.asarray(enu, float) @ _enu_rotation(origin[0], origin[1]) + geodetic_to_ecef(*origin)
    return ecef_to_geodetic(ecef)


# --------------------------------------------------------------------------- pycolmap interop


def pose_from_rigid3d(rigid) -> Pose:
    """A pycolmap ``Rigid3d`` (cam_from_world; its quaternion is stored x, y, z, w) as a Pose."""
    return Pose(np.asarray(rigid.rotation.matrix(), float), np.asarray(rigid.translation, float))


def sim3_to_pycolmap(sim: Sim3):
    import pycolmap

    return pycolmap.Sim3d(
        sim.scale, pycolmap.Rotation3d(np.asarray(sim.rotation, float)), np.asarray(sim.translation, float)
    )


def up_from_cameras(world_from_cam_rotations: np.ndarray) -> tuple[np.ndarray, float]:
    """World 'up' from upright cameras: each camera's x axis (right) is horizontal when it has no roll.

    Input: (N, 3, 3) cam_from_world rotations. Returns (unit up vector in the world frame, RMS of the x axes'
    component along it — the mean |sin(roll)|-like residual, 0 for perfectly upright cameras). The sign is chosen
    so that the cameras' y axes (image down) point, on average, against it.
    """
    r = np.asarray(world_from_cam_rotations, float)
    x_axes = r[:, 0, :]  # rows of cam_from_world = camera axes in world coordinates
    y_axes = r[:, 1, :]
    _, s, vt = np.linalg.svd(x_axes, full_matrices=False)
    up = vt[-1]
    if np.dot(up, y_axes.mean(0)) > 0:
        up = -up
    return up / np.linalg.norm(up), float(s[-1] / np.sqrt(len(r)))


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation (3, 3) taking the direction of vector a onto that of vector b (scipy's
    ``Rotation.align_vectors``; the antipodal case turns 180° about an axis perpendicular to a)."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    with warnings.catch_warnings():  # one vector pair: scipy warns that the rotation about it is not determined
        warnings.simplefilter("ignore", UserWarning)
        return Rotation.align_vectors(b[None], a[None])[0].as_matrix()
