"""A small analytic street scene with exact cameras, for tests and benchmarks that need no SfM run.

Two textured blocks on a textured ground slab under a sky gradient, ray-cast exactly (numpy), seen by a ring
of street-level pinhole cameras. :func:`write_scene` writes what the neural stage reads: the images under
``layout.images_dir("contemporary")`` and a COLMAP model in ENU metres at ``layout.enu_model_dir`` whose
sparse points are sampled on the true surfaces. :func:`surface_distance` and :func:`surface_normal` give the
exact geometry for checks.
"""

from __future__ import annotations

import cv2
import numpy as np

from histscene.geometry import Pose, look_at_cam_from_world
from histscene.layout import SceneLayout, atomic_path

# axis-aligned boxes (lo, hi), ENU metres: the ground slab, a gate-like block, a side block
BOXES = np.array(
    [
        [[-14.0, -14.0, -1.0], [14.0, 14.0, 0.0]],
        [[-2.5, -1.0, 0.0], [2.5, 1.0, 4.0]],
        [[3.5, -4.0, 0.0], [5.5, -2.0, 2.5]],
    ]
)
SUN = np.array([0.4, -0.5, 0.77]) / np.linalg.norm([0.4, -0.5, 0.77])


def _hit(origins: np.ndarray, dirs: np.ndarray):
    """Nearest hit of rays (N, 3) on the boxes: distance (N,) (inf: none), box index, face normal (N, 3)."""
    best_t = np.full(len(origins), np.inf)
    best_n = np.zeros_like(origins)
    best_b = np.full(len(origins), -1)
    safe = np.where(np.abs(dirs) < 1e-12, 1e-12, dirs)
    for b, (lo, hi) in enumerate(BOXES):
        t0, t1 = (lo - origins) / safe, (hi - origins) / safe
        tmin, tmax = np.minimum(t0, t1), np.maximum(t0, t1)
        near, far = tmin.max(1), tmax.min(1)
        ok = (near <= far) & (near > 1e-6) & (near < best_t)
        axis = tmin.argmax(1)
        n = np.zeros_like(origins)
        n[np.arange(len(n)), axis] = -np.sign(safe[np.arange(len(n)), axis])
        best_t = np.where(ok, near, best_t)
        best_n = np.where(ok[:, None], n, best_n)
        best_b = np.where(ok, b, best_b)
    return best_t, best_b, best_n


def _albedo(p: np.ndarray, box: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Procedural texture (N, 3) in [0, 1] at surface points p (N, 3)."""
    axis = np.abs(normal).argmax(1)
    uv = np.stack([np.where(axis == 0, p[:, 1], p[:, 0]), np.where(axis == 2, p[:, 1], p[:, 2])], 1)
    base = np.array([[0.45, 0.42, 0.38], [0.75, 0.62, 0.45], [0.35, 0.45, 0.65]])[np.maximum(box, 0)]
    checker = ((np.floor(uv[:, 0] / 1.0) + np.floor(uv[:, 1] / 1.0)) % 2)[:, None]
    stripes = 0.5 + 0.5 * np.sin(uv[:, :1] * 2.1 + uv[:, 1:] * 1.3 + axis[:, None])
    return np.clip(base * (0.75 + 0.25 * checker) + 0.12 * stripes - 0.06, 0, 1)


def render(pose: Pose, K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact image (H, W, 3) float in [0, 1] and z-depth (H, W) metres (inf: sky) at cam_from_world ``pose``."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1)
    d_cam = pix @ np.linalg.inv(K).T
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    dirs = d_cam @ pose.rotation
    origins = np.broadcast_to(pose.centre, dirs.shape)
    t, box, n = _hit(origins, dirs)
    hit = np.isfinite(t)
    p = origins + np.where(hit, t, 0)[:, None] * dirs
    shade = 0.35 + 0.65 * np.clip(n @ SUN, 0, 1)
    rgb = _albedo(p, box, n) * shade[:, None]
    sky = np.stack([0.55 + 0.25 * dirs[:, 2], 0.7 + 0.2 * dirs[:, 2], 0.95 * np.ones(len(dirs))], 1)
    rgb = np.where(hit[:, None], rgb, np.clip(sky, 0, 1))
    depth = np.where(hit, t * d_cam[:, 2], np.inf)
    return rgb.reshape(height, width, 3), depth.reshape(height, width)


def cameras(num: int, width: int, height: int, seed: int = 0) -> list[tuple[str, Pose, np.ndarray]]:
    """A ring of street-level cameras (name, cam_from_world pose, K) looking at the central block."""
    rng = np.random.default_rng(seed)
    f = 0.9 * width
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]])
    out = []
    for i in range(num):
        a = 2 * np.pi * i / num + rng.uniform(-0.1, 0.1)
        r = rng.uniform(9.0, 12.0)
        centre = np.array([r * np.cos(a), r * np.sin(a), rng.uniform(1.5, 3.0)])
        target = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(1.0, 2.5)])
        out.append((f"c{i:03d}.png", look_at_cam_from_world(centre, target), K))
    return out


def surface_points(num: int, seed: int = 0) -> np.ndarray:
    """Points (num, 3) on the visible surfaces (block sides and tops, the ground near the blocks), ENU m."""
    rng = np.random.default_rng(seed)
    pts = []
    while sum(len(p) for p in pts) < num:
        x = rng.uniform([-8, -8, 0], [8, 8, 4.5], size=(4 * num, 3))
        x[:num, 2] = 0.0  # a share on the ground
        box = rng.integers(1, len(BOXES), size=3 * num)  # the rest snapped onto a random block face
        lo, hi = BOXES[box, 0], BOXES[box, 1]
        y = rng.uniform(lo, hi)
        axis = rng.integers(0, 3, size=len(y))
        side = rng.integers(0, 2, size=len(y))
        y[np.arange(len(y)), axis] = np.where(side[:, None] == 1, hi, lo)[np.arange(len(y)), axis]
        x[num:] = y
        x = x[rng.permutation(len(x))]
        d = surface_distance(x)
        pts.append(x[(d < 1e-6) & (x[:, 2] >= 0)])
    return np.concatenate(pts)[:num]


def surface_distance(points: np.ndarray) -> np.ndarray:
    """Unsigned distance (N,) metres from points (N, 3) to the nearest box surface."""
    p = np.asarray(points, float)[:, None, :]
    lo, hi = BOXES[None, :, 0], BOXES[None, :, 1]
    outside = np.linalg.norm(np.maximum(np.maximum(lo - p, p - hi), 0), axis=-1)
    inside = np.minimum(p - lo, hi - p).min(-1)
    return np.where(outside > 0, outside, inside.clip(min=0)).min(1)


def surface_normal(points: np.ndarray) -> np.ndarray:
    """Outward unit normal (N, 3) of the nearest box face to each point (N, 3)."""
    p = np.asarray(points, float)
    best = np.full(len(p), np.inf)
    normal = np.zeros_like(p)
    for lo, hi in BOXES:
        for axis in range(3):
            for side, value in ((-1, lo[axis]), (1, hi[axis])):
                q = p.copy()
                q[:, axis] = value
                others = [a for a in range(3) if a != axis]
                q[:, others] = np.clip(q[:, others], lo[others], hi[others])
                d = np.linalg.norm(p - q, axis=1)
                better = d < best
                best = np.where(better, d, best)
                n = np.zeros(3)
                n[axis] = side
                normal[better] = n
    return normal


def write_scene(
    layout: SceneLayout,
    *,
    num_images: int = 24,
    width: int = 64,
    height: int = 48,
    num_points: int = 400,
    seed: int = 0,
) -> list[tuple[str, Pose, np.ndarray]]:
    """Render the scene into ``layout`` (images + ENU COLMAP model); returns the cameras (name, pose, K)."""
    import pycolmap

    cams = cameras(num_images, width, height, seed)
    folder = layout.images_dir("contemporary")
    folder.mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction()
    K = cams[0][2]
    cam = pycolmap.Camera(
        camera_id=1, model="PINHOLE", width=width, height=height, params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    )
    rec.add_camera_with_trivial_rig(cam)
    for i, (name, pose, K) in enumerate(cams, start=1):
        rgb, _ = render(pose, K, width, height)
        with atomic_path(folder / name) as tmp:
            cv2.imwrite(str(tmp), cv2.cvtColor((rgb * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR))
        rigid = pycolmap.Rigid3d(pycolmap.Rotation3d(pose.rotation), pose.translation)
        # model image names are paths relative to the scene folder, as the build's reconstruct stage writes them
        image = pycolmap.Image(image_id=i, name=layout.rel(folder / name), camera_id=1)
        rec.add_image_with_trivial_frame(image, rigid)
    for x in surface_points(num_points, seed):
        rec.add_point3D(x, pycolmap.Track(), np.array([128, 128, 128], np.uint8))
    layout.enu_model_dir.mkdir(parents=True, exist_ok=True)
    rec.write(str(layout.enu_model_dir))
    return cams
