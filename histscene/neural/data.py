"""Training data for the neural scene: contemporary images, their SfM poses, rays, the scene box.

Pixel convention: COLMAP's, the centre of pixel (col i, row j) is at image coordinates (i + 0.5, j + 0.5).
Rays are in the scene's ENU frame (metres): ``origin`` is the camera centre, ``direction`` a unit vector.
Lens distortion is removed exactly by un-projecting every pixel centre through the camera model
(``pycolmap.Camera.cam_from_img``) instead of resampling the image.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from histscene.geometry import Pose
from histscene.layout import SceneLayout
from histscene.neural.config import TensorfConfig


@dataclass(frozen=True)
class View:
    """One contemporary image at training resolution."""

    name: str  # image name in the SfM model (= file name under images/contemporary)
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
    fingerprint: str  # hash of the model's image names + camera poses: ties a checkpoint to this scene
    num_images: int  # all model images (the size of the appearance-code table)


def read_model(layout: SceneLayout):
    """The ENU-frame SfM model (``pycolmap.Reconstruction``), with a clear error if it is missing."""
    import pycolmap

    path = layout.enu_model_dir
    if not (path / "images.bin").exists() and not (path / "images.txt").exists():
        raise FileNotFoundError(f"{path}: no SfM model in the ENU frame (run the reconstruct and align stages)")
    return pycolmap.Reconstruction(str(path))


def camera_centres(layout: SceneLayout) -> np.ndarray:
    """Centres (M, 3) ENU metres of the posed images of the ENU model (the viewpoints of the ray-cache snap)."""
    rec = read_model(layout)
    out = []
    for im in rec.images.values():
        if im.has_pose:
            rigid = im.cam_from_world()
            r, t = np.asarray(rigid.rotation.matrix()), np.asarray(rigid.translation)
            out.append(-r.T @ t)
    return np.array(out, dtype=np.float64).reshape(-1, 3)


def scene_box(points: np.ndarray, cfg: TensorfConfig, where: str) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box (min, max), each (3,), from sparse points (N, 3) by robust per-axis percentiles."""
    points = np.asarray(points, float).reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) < cfg.min_points:
        raise ValueError(
            f"{where}: only {len(points)} sparse 3-D points; at least {cfg.min_points} are needed to bound "
            "the scene box (neural preset field min_points)"
        )
    lo, hi = np.percentile(points, cfg.box_percentiles, axis=0)
    size = hi - lo
    if not size.max() > 0:
        raise ValueError(f"{where}: the sparse points are degenerate (box size {size.round(3)} m in ENU)")
    size = np.maximum(size, 0.05 * size.max())  # a flat point cloud still needs a thick box
    centre = (lo + hi) / 2
    half = size / 2 * (1 + 2 * cfg.box_margin)
    return (centre - half).astype(np.float32), (centre + half).astype(np.float32)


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


def _load_view(image, camera, index: int, path: Path, max_size: int) -> View:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(f"{path}: image {image.name!r} of the SfM model is missing or unreadable")
    h0, w0 = bgr.shape[:2]
    if (w0, h0) != (camera.width, camera.height):
        raise ValueError(
            f"{path}: image is {w0}x{h0} px but camera {camera.camera_id} in the model is "
            f"{camera.width}x{camera.height} px"
        )
    scale = min(1.0, max_size / max(w0, h0))
    w, h = max(1, round(w0 * scale)), max(1, round(h0 * scale))
    if (w, h) != (w0, h0):
        bgr = cv2.resize(bgr, (w, h), interpolation=cv2.INTER_AREA)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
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
    rec = read_model(layout)
    where = str(layout.enu_model_dir)
    points = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
    box_min, box_max = scene_box(points, cfg, where)
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if len(images) < 2:
        raise ValueError(f"{where}: {len(images)} posed image(s); the neural scene needs at least 2")
    folder = layout.images_dir("contemporary")
    missing = [im.name for im in images if not (folder / im.name).exists()]
    if missing:
        raise FileNotFoundError(
            f"{folder}: {len(missing)} image(s) of the SfM model are missing, e.g. {', '.join(missing[:3])}"
        )
    h = hashlib.sha256()
    views = []
    for i, im in enumerate(images):
        view = _load_view(im, rec.cameras[im.camera_id], i, folder / im.name, cfg.max_image_size)
        views.append(view)
        h.update(im.name.encode())
        h.update(np.round(view.pose.matrix(), 4).tobytes())
    k = max(2, cfg.holdout_every)
    test = [v for i, v in enumerate(views) if i % k == k - 1]
    train = [v for i, v in enumerate(views) if i % k != k - 1]
    return SceneData(train, test, box_min, box_max, h.hexdigest()[:16], len(views))
