"""Sparse-model renderer: z-buffered splats of the SfM points, coloured by the points' colours.

A sparse model has holes and no surfaces, so the render is an approximation: each point becomes a disc whose
radius in pixels follows its depth (``point_size_m`` in the world), the nearest disc wins every pixel, and a
normalised convolution fills the small gaps between discs. Points behind a surface can show through gaps in
its sparse points; the diagnostics are computed only where the render has content (``opacity``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from histscene.geometry import Pose


@dataclass(kw_only=True)
class SparseRenderConfig:
    point_size_m: float | None = None  # world diameter of a splat; None: 1.5 x the median point spacing
    spacing_factor: float = 1.5  # splat diameter / median nearest-neighbour spacing: closes most gaps
    max_radius_px: int = 6  # cap: a disc costs radius^2 pixels, and large discs smear edges
    near_m: float = 0.1  # points closer than this to the camera are dropped (metres, camera z)
    fill_sigma_px: float = 1.0  # normalised-convolution hole fill (Gaussian sigma, px); 0 disables it
    fill_min_weight: float = 0.3  # a filled pixel needs this much neighbouring support to count as covered


class SparseRenderer:
    """Renders points ``xyz`` (N, 3) (world, metres) with colours ``rgb`` (N, 3) uint8."""

    name = "sparse"

    def __init__(self, xyz: np.ndarray, rgb: np.ndarray, config: SparseRenderConfig | None = None):
        self.config = config or SparseRenderConfig()
        self.xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        self.rgb = np.asarray(rgb, dtype=np.float32).reshape(-1, 3) / 255.0
        if len(self.xyz) != len(self.rgb):
            raise ValueError(f"sparse renderer: {len(self.xyz)} points but {len(self.rgb)} colours")
        self.point_size_m = (
            self.config.point_size_m
            if self.config.point_size_m is not None
            else self.config.spacing_factor * median_spacing(self.xyz)
        )

    @classmethod
    def from_model(cls, model_dir: str | Path, config: SparseRenderConfig | None = None) -> SparseRenderer:
        """Load the points of a COLMAP model folder (binary or text)."""
        xyz, rgb = load_points(model_dir)
        return cls(xyz, rgb, config)

    def render(self, pose: Pose, K: np.ndarray, width: int, height: int) -> dict:
        """Render at cam_from_world ``pose`` with pinhole ``K`` (3, 3) into a ``height`` x ``width`` image.

        ``K`` follows COLMAP's pixel convention (the top-left pixel's centre is at (0.5, 0.5)).

        Returns rgb (H, W, 3) float32 in [0, 1], depth (H, W) float32 metres (camera z, inf where empty),
        opacity (H, W) float32 in [0, 1] (1 where a point covers the pixel, the fill weight in filled gaps).
        """
        width, height = int(width), int(height)
        K = np.asarray(K, float)
        cam = pose.transform(self.xyz)
        z = cam[:, 2]
        front = z > self.config.near_m
        cam, z, col = cam[front], z[front], self.rgb[front]
        u = K[0, 0] * cam[:, 0] / z + K[0, 1] * cam[:, 1] / z + K[0, 2]
        v = K[1, 1] * cam[:, 1] / z + K[1, 2]
        f = 0.5 * (K[0, 0] + K[1, 1])
        radius = np.clip(np.rint(0.5 * f * self.point_size_m / z), 0, self.config.max_radius_px).astype(int)
        margin = self.config.max_radius_px + 1
        inside = (u > -margin) & (u < width + margin) & (v > -margin) & (v < height + margin)
        # COLMAP pixel convention: pixel (i, j) spans [i, i + 1) x [j, j + 1), its centre at (i + 0.5, j + 0.5)
        ui, vi = np.floor(u[inside]).astype(np.int64), np.floor(v[inside]).astype(np.int64)
        z, col, radius = z[inside], col[inside], radius[inside]

        idx_parts, z_parts, c_parts = [], [], []
        for r in np.unique(radius):  # one group per disc size: at most max_radius_px + 1 groups
            sel = radius == r
            dy, dx = np.mgrid[-r : r + 1, -r : r + 1]
            disc = dx**2 + dy**2 <= r * r + r  # a digital disc (r=1 gives the 3x3 cross-plus-corners)
            dx, dy = dx[disc], dy[disc]
            px = ui[sel, None] + dx[None]
            py = vi[sel, None] + dy[None]
            ok = (px >= 0) & (px < width) & (py >= 0) & (py < height)
            idx_parts.append((py * width + px)[ok])
            z_parts.append(np.broadcast_to(z[sel, None], px.shape)[ok])
            c_parts.append(np.broadcast_to(np.arange(len(z))[sel, None], px.shape)[ok])
        rgb = np.zeros((height * width, 3), np.float32)
        depth = np.full(height * width, np.inf)
        if idx_parts:
            idx = np.concatenate(idx_parts)
            zz = np.concatenate(z_parts)
            ci = np.concatenate(c_parts)
            np.minimum.at(depth, idx, zz)
            win = zz <= depth[idx]  # the nearest splat of each pixel (ties: equal depth, either colour)
            rgb[idx[win]] = col[ci[win]]
        covered = np.isfinite(depth).reshape(height, width).astype(np.float32)
        rgb = rgb.reshape(height, width, 3)
        depth = depth.reshape(height, width).astype(np.float32)
        opacity = covered
        sigma = self.config.fill_sigma_px
        if sigma > 0 and covered.any():
            weight = cv2.GaussianBlur(covered, (0, 0), sigma)
            blurred = cv2.GaussianBlur(rgb * covered[..., None], (0, 0), sigma)
            gap = (covered == 0) & (weight >= self.config.fill_min_weight)
            rgb[gap] = blurred[gap] / weight[gap, None]
            opacity = np.where(gap, np.minimum(weight * 2.0, 1.0), covered).astype(np.float32)
        return {"rgb": np.clip(rgb, 0.0, 1.0), "depth": depth, "opacity": opacity}


def median_spacing(xyz: np.ndarray, sample: int = 20000, seed: int = 0) -> float:
    """Median distance (world units) from a point to its nearest neighbour, on a seeded sample of points."""
    from scipy.spatial import cKDTree

    xyz = np.asarray(xyz, float)
    if len(xyz) < 2:
        return 0.1
    tree = cKDTree(xyz)
    rng = np.random.default_rng(seed)
    probe = xyz[rng.choice(len(xyz), min(sample, len(xyz)), replace=False)]
    dist, _ = tree.query(probe, k=2)
    spacing = float(np.median(dist[:, 1]))
    return spacing if spacing > 0 else 0.1


def load_points(model_dir: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """xyz (N, 3) float64 and rgb (N, 3) uint8 of a COLMAP model's points3D."""
    from histscene.io import read_model

    rec = read_model(Path(model_dir))
    pts = rec.points3D
    xyz = np.array([p.xyz for p in pts.values()], float).reshape(-1, 3)
    rgb = np.array([p.color for p in pts.values()], np.uint8).reshape(-1, 3)
    return xyz, rgb
