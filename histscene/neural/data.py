"""Training data for the neural scene: contemporary images, their SfM poses, rays, the scene box.

Pixel convention: COLMAP's, the centre of pixel (col i, row j) is at image coordinates (i + 0.5, j + 0.5).
Rays are in the scene's ENU frame (metres): ``origin`` is the camera centre, ``direction`` a unit vector.
Lens distortion is removed exactly by un-projecting every pixel centre through the camera model
(``pycolmap.Camera.cam_from_img``) instead of resampling the image.
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from histscene.errors import HistsceneError
from histscene.geometry import Pose
from histscene.io import load_model, read_rgb
from histscene.layout import SceneLayout
from histscene.neural.config import TensorfConfig


@dataclass(frozen=True)
class View:
    """One contemporary image at training resolution."""

    name: str  # image name in the SfM model: the image's path relative to the scene folder (manifest ``path``)
    index: int  # position in the sorted list of model images (the appearance-code index)
    pose: Pose  # cam_from_world, ENU, OpenCV axes
    rgb: np.ndarray  # (H, W, 3) float32 in [0, 1]
    origins: np.ndarray  # (H*W, 3) float32, ENU metres
    directions: np.ndarray  # (H*W, 3) float32, unit, ENU
    z_scale: np.ndarray  # (H*W,) float32: cos of the angle to the optical axis (ray depth -> z-depth)

    @property
    def shape(self) -> tuple[int, int]:
        return self.rgb.shape[0], self.rgb.shape[1]


@dataclass(frozen=True)
class SceneData:
    train: list[View]
    test: list[View]
    box_min: np.ndarray  # (3,) ENU metres
    box_max: np.ndarray  # (3,) ENU metres
    # the flat ground of the "envmap_ground" background: height (ENU m) and (x, y) rectangle lo, hi (2,) m
    ground_z: float
    ground_lo: np.ndarray
    ground_hi: np.ndarray
    # the "room" background: walls at the (x, y) rectangle room_lo, room_hi (2,) m, ceiling room_top (ENU m)
    room_lo: np.ndarray
    room_hi: np.ndarray
    room_top: float
    fingerprint: str  # hash of the model's image names + camera poses: ties a checkpoint to this scene
    num_images: int  # all model images (the size of the appearance-code table)


def camera_centres(layout: SceneLayout) -> np.ndarray:
    """Centres (M, 3) ENU metres of the posed images of the ENU model (the viewpoints of the ray-cache snap)."""
    rec = load_model(layout)
    out = []
    for im in rec.images.values():
        if im.has_pose:
            rigid = im.cam_from_world()
            r, t = np.asarray(rigid.rotation.matrix()), np.asarray(rigid.translation)
            out.append(-r.T @ t)
    return np.array(out, dtype=np.float64).reshape(-1, 3)


def camera_axes(images) -> tuple[np.ndarray, np.ndarray]:
    """Centres (M, 3) ENU metres and unit optical axes (M, 3) (camera +z in ENU) of posed model images."""
    centres, axes = [], []
    for im in images:
        rigid = im.cam_from_world()
        r, t = np.asarray(rigid.rotation.matrix()), np.asarray(rigid.translation)
        centres.append(-r.T @ t)
        axes.append(r[2])
    return np.array(centres, float).reshape(-1, 3), np.array(axes, float).reshape(-1, 3)


def _box_from_points(
    points: np.ndarray, cfg: TensorfConfig, where: str, margin: float | None = None, top: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis percentiles ``cfg.box_percentiles`` of points (N, 3), grown by ``margin`` (default
    ``cfg.box_margin``) of the size on each side, and upwards (+z) by ``top`` (default ``margin``)."""
    margin = cfg.box_margin if margin is None else margin
    top = margin if top is None else top
    lo, hi = np.percentile(points, cfg.box_percentiles, axis=0)
    size = hi - lo
    if not size.max() > 0:
        raise HistsceneError(f"{where}: the sparse points are degenerate (box size {size.round(3)} m in ENU)")
    size = np.maximum(size, 0.05 * size.max())  # a flat point cloud still needs a thick box
    centre = (lo + hi) / 2
    half = size / 2 * (1 + 2 * margin)
    hi = centre + half
    hi[2] = centre[2] + size[2] / 2 * (1 + 2 * top)
    return (centre - half).astype(np.float32), hi.astype(np.float32)


def _box_all_points(points, centres, axes, cfg, where):
    """``points`` mode: every sparse point counts (the scene box of object-centric captures)."""
    return _box_from_points(points, cfg, where)


def landmark_scores(points: np.ndarray, centres: np.ndarray, axes: np.ndarray, cone_deg: float) -> np.ndarray:
    """Per point (N,): how many cameras (centres / unit optical axes (M, 3)) see it within ``cone_deg`` of
    their optical axis, in front of them (the central part of the image, where a photographer puts the
    subject)."""
    cos_max = np.cos(np.radians(cone_deg))
    score = np.zeros(len(points), np.int64)
    for c, a in zip(centres, axes, strict=True):
        v = points - c
        dist = np.linalg.norm(v, axis=1)
        score += (v @ a) > cos_max * np.maximum(dist, 1e-9)
    return score


def axes_convergence(centres: np.ndarray, axes: np.ndarray, iterations: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """The point (3,) nearest to the cameras' optical axes (robust least squares) and the per-camera weights.

    Iteratively reweighted: a camera whose axis passes at distance ``e`` gets weight ``1 / (1 + (e / s)^2)``
    with ``s`` = 1.5 x the median distance, and 0 when the point lies behind it (photos of something else).
    """
    w = np.ones(len(centres))
    p = centres.mean(0)
    for _ in range(iterations):
        proj = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]  # (M, 3, 3) onto each axis' normal plane
        a = (w[:, None, None] * proj).sum(0)
        b = (w[:, None, None] * proj @ centres[:, :, None]).sum(0)[:, 0]
        if np.linalg.matrix_rank(a) < 3:
            break
        p = np.linalg.solve(a, b)
        v = p - centres
        along = (v * axes).sum(1)
        err = np.linalg.norm(v - along[:, None] * axes, axis=1)
        s = 1.5 * np.median(err) + 1e-9
        w = np.where(along > 0, 1 / (1 + (err / s) ** 2), 0.0)
        if not w.any():
            break
    return p, w


def _box_landmark(points, centres, axes, cfg, where):
    """``landmark`` mode: the box of the points the cameras look at.

    Street-level photographs frame the landmark. The point where the cameras' optical axes converge is found
    by robust least squares; points farther from it than ``cfg.landmark_radius`` x the median distance of the
    cameras facing it are dropped (facades beyond the landmark lie on the same axes). The rest are scored
    by the number of cameras that see them within ``cfg.landmark_cone_deg`` of their optical axis, and the
    box is the percentile box of the points scoring at least the ``cfg.landmark_score_percentile``-th
    percentile. Facades, streets and the ground far from the landmark fall outside; the background model
    takes them.
    """
    if len(centres) < 2:
        return _box_from_points(points, cfg, where)
    p, w = axes_convergence(centres, axes)
    facing = w > 0.5 * w.max()
    radius = cfg.landmark_radius * float(np.median(np.linalg.norm(centres[facing] - p, axis=1)))
    near = points[np.linalg.norm(points - p, axis=1) <= radius]
    score = landmark_scores(near, centres, axes, cfg.landmark_cone_deg) if len(near) else np.zeros(0)
    keep = near[score >= np.percentile(score, cfg.landmark_score_percentile)] if len(near) else near
    if len(keep) < cfg.min_points:
        raise HistsceneError(
            f"{where}: only {len(keep)} sparse points lie near the cameras' optical axes; at least "
            f"{cfg.min_points} are needed (neural preset fields landmark_cone_deg, landmark_score_percentile, "
            "or box_mode = 'points')"
        )
    return _box_from_points(keep, cfg, where, cfg.landmark_margin, cfg.landmark_margin_top)


BOX_MODES = {"points": _box_all_points, "landmark": _box_landmark}


def scene_box(
    points: np.ndarray,
    cfg: TensorfConfig,
    where: str,
    centres: np.ndarray | None = None,
    axes: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box (min, max), each (3,) ENU metres, from sparse points (N, 3) by robust percentiles.

    ``cfg.box_mode`` (``BOX_MODES``) picks which points count: ``points`` all of them, ``landmark`` those near
    the optical axes of the cameras (``centres``, unit ``axes``, (M, 3) ENU; without cameras: all points).
    """
    points = np.asarray(points, float).reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) < cfg.min_points:
        raise HistsceneError(
            f"{where}: only {len(points)} sparse 3-D points; at least {cfg.min_points} are needed to bound "
            "the scene box (neural preset field min_points)"
        )
    if cfg.box_mode not in BOX_MODES:
        raise HistsceneError(f"unknown neural box_mode {cfg.box_mode!r}; known: {', '.join(BOX_MODES)}")
    centres = np.zeros((0, 3)) if centres is None else np.asarray(centres, float).reshape(-1, 3)
    axes = np.zeros((0, 3)) if axes is None else np.asarray(axes, float).reshape(-1, 3)
    return BOX_MODES[cfg.box_mode](points, centres, axes, cfg, where)


def pixel_rays(pose: Pose, dirs_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World rays for camera-frame directions (N, 3) (z forward): origins, unit directions, z-scale (N,)."""
    norm = np.linalg.norm(dirs_cam, axis=1, keepdims=True)
    d_cam = dirs_cam / norm
    d_world = d_cam @ pose.rotation  # R^T d, row-wise
    origins = np.broadcast_to(pose.centre, d_world.shape)
    return origins.astype(np.float32), d_world.astype(np.float32), d_cam[:, 2].astype(np.float32)


def pinhole_dirs(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Camera-frame directions (H*W, 3) of the pixel centres of a pinhole camera ``K`` (COLMAP convention)."""
    K = np.asarray(K, float)
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
    return pix @ np.linalg.inv(K).T


def model_image_path(layout: SceneLayout, name: str) -> Path:
    """The file of SfM model image ``name``: model image names are the manifest's ``path`` column, i.e. paths
    relative to the scene folder (``images/contemporary/<image id>.jpg``, docs/CONTRACTS.md)."""
    return layout.abs(name)


def _load_view(image, camera, index: int, path: Path, max_size: int) -> View:
    try:
        rgb = read_rgb(path)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: image {image.name!r} of the SfM model is missing") from None
    h0, w0 = rgb.shape[:2]
    if (w0, h0) != (camera.width, camera.height):
        raise HistsceneError(
            f"{path}: image is {w0}x{h0} px but camera {camera.camera_id} in the model is "
            f"{camera.width}x{camera.height} px"
        )
    scale = min(1.0, max_size / max(w0, h0))
    w, h = max(1, round(w0 * scale)), max(1, round(h0 * scale))
    if (w, h) != (w0, h0):
        rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    rgb = rgb.astype(np.float32) / 255.0
    u, v = np.meshgrid((np.arange(w) + 0.5) * (w0 / w), (np.arange(h) + 0.5) * (h0 / h))
    xy = camera.cam_from_img(np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64))
    dirs = np.concatenate([np.asarray(xy, float), np.ones((xy.shape[0], 1))], axis=1)
    rigid = image.cam_from_world()
    pose = Pose(np.asarray(rigid.rotation.matrix()), np.asarray(rigid.translation))
    origins, directions, z_scale = pixel_rays(pose, dirs)
    return View(image.name, index, pose, rgb, origins, directions, z_scale)


def load_scene(layout: SceneLayout, cfg: TensorfConfig) -> SceneData:
    """Contemporary images of the ENU model at training resolution, split into train / held-out views.

    Held out: every ``cfg.holdout_every``-th image in name order (a fixed share, independent of the seed).
    """
    rec = load_model(layout)
    where = str(layout.enu_model_dir)
    points = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    box_min, box_max = scene_box(points, cfg, where, *camera_axes(images))
    if len(images) < 2:
        raise HistsceneError(f"{where}: {len(images)} posed image(s); the neural scene needs at least 2")
    missing = [im.name for im in images if not model_image_path(layout, im.name).exists()]
    if missing:
        raise FileNotFoundError(
            f"{layout.dir}: {len(missing)} image(s) of the SfM model {where} are missing, e.g. "
            f"{', '.join(missing[:3])} (model image names are paths relative to the scene folder)"
        )
    h = hashlib.sha256()
    views = []
    for i, im in enumerate(images):
        view = _load_view(im, rec.cameras[im.camera_id], i, model_image_path(layout, im.name), cfg.max_image_size)
        views.append(view)
        h.update(im.name.encode())
        h.update(np.round(view.pose.matrix(), 4).tobytes())
    k = max(2, cfg.holdout_every)
    test = [v for i, v in enumerate(views) if i % k == k - 1]
    train = [v for i, v in enumerate(views) if i % k != k - 1]
    ground_z, ground_lo, ground_hi, room_lo, room_hi, top = ground_plane(points, cfg)
    return SceneData(
        train,
        test,
        box_min,
        box_max,
        ground_z,
        ground_lo,
        ground_hi,
        room_lo,
        room_hi,
        top,
        h.hexdigest()[:16],
        len(views),
    )


def ground_plane(points: np.ndarray, cfg: TensorfConfig):
    """The flat ground and the room of the backgrounds, from sparse points (N, 3), ENU metres.

    Returns ``(z, ground_lo, ground_hi, room_lo, room_hi, room_top)``: the height ``cfg.ground_percentile``
    of the points' z; the (x, y) rectangle (2,), (2,) of the percentile box of all points (``box_percentiles``
    grown by ``box_margin``: the ground plane may reach past the facades, they hide it); and the room's
    walls and ceiling, the ``cfg.room_percentiles`` box grown by ``cfg.room_margin``.
    """
    points = np.asarray(points, float).reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1)]
    lo, hi = _box_from_points(points, cfg, "ground plane")
    room = dataclasses.replace(cfg, box_percentiles=cfg.room_percentiles)
    rlo, rhi = _box_from_points(points, room, "room", cfg.room_margin)
    z = float(np.percentile(points[:, 2], cfg.ground_percentile))
    return z, lo[:2], hi[:2], rlo[:2], rhi[:2], float(rhi[2])
