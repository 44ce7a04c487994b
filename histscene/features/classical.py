"""Classical offline substitutes for the learned embedders (no weights needed, deterministic).

They are used automatically, with a warning, when CLIP or DINOv2 weights are not available, and every
output made with them records ``embedder_used`` and ``fallback: true``. Both work on grey images so that the
colour difference between historic and contemporary photographs does not dominate.

- ``classical-global``: fine-scale texture statistics that survive the historic look: the grey image (long
  side 256 px) is contrast-equalised with CLAHE (which undoes low contrast, fading and vignetting), then
  rotation-invariant uniform local binary pattern histograms (8 neighbours at radii 1 and 2 px) are taken over
  the whole image, Hellinger-mapped (square root of the bin shares) and L2-normalised. LBP codes depend only on
  the order of grey values, so sepia toning, brightness and gamma changes do not move them. Appended, with
  weight 0.25, is a coarse layout term: the gradient-orientation pyramid below at 1x1 and 2x2 cells (texture
  alone confuses flat, noisy scenes; layout alone does not separate the demo's landmark views).
- ``classical-gradient``: the earlier spatial pyramid (1x1, 2x2, 4x4 cells) of magnitude-weighted, unsigned
  gradient orientation histograms; kept for comparison (it does not separate landmark views on the demo).
- ``classical-patch``: DAISY descriptors at two radii, centred on the 16 x 16 patch grid of the DINOv2 crop
  (short side 256 px, centre crop 224 px, 14 px patches), concatenated, projected to a fixed width with a
  seeded orthonormal matrix and L2-normalised per patch.
"""

from __future__ import annotations

import numpy as np

from histscene.errors import HistsceneError
from histscene.features.base import l2_normalise, resize_short_center_crop, to_grey


def _orientation_pyramid(grey: np.ndarray, *, sigma: float, bins: int, levels: tuple[int, ...]) -> np.ndarray:
    """Spatial-pyramid gradient descriptor of one grey image (H, W) at one gradient scale -> (K,)."""
    from scipy import ndimage

    g = ndimage.gaussian_filter(grey, sigma)
    gx, gy = ndimage.sobel(g, axis=1), ndimage.sobel(g, axis=0)
    mag = np.hypot(gx, gy)
    ori = np.mod(np.arctan2(gy, gx), np.pi)  # unsigned: an edge's polarity flips with lighting and ageing
    b = np.minimum((ori / np.pi * bins).astype(int), bins - 1)
    h, w = grey.shape
    total = mag.sum() + 1e-8
    parts = []
    for n in levels:
        ys, xs = np.linspace(0, h, n + 1).astype(int), np.linspace(0, w, n + 1).astype(int)
        hist = np.zeros((n, n, bins), np.float64)
        energy = np.zeros((n, n), np.float64)
        for i in range(n):
            for j in range(n):
                m = mag[ys[i] : ys[i + 1], xs[j] : xs[j + 1]].ravel()
                hb = b[ys[i] : ys[i + 1], xs[j] : xs[j + 1]].ravel()
                hist[i, j] = np.bincount(hb, weights=m, minlength=bins)
                energy[i, j] = m.sum() / total
        shape = np.sqrt(hist / (hist.sum(-1, keepdims=True) + 1e-8))  # Hellinger map of each cell's shape
        weight = 1.0 / np.sqrt(n * n)  # every level contributes equally
        parts += [weight * shape.ravel(), np.sqrt(energy.ravel())]
    return np.concatenate(parts)


def clahe_grey(image: np.ndarray, *, long_side: int, clip_limit: float, tiles: int) -> np.ndarray:
    """RGB uint8 (H, W, 3) -> grey uint8 (h, w), long side ``long_side`` px (area resampling), CLAHE-equalised.

    CLAHE (contrast-limited adaptive histogram equalisation) on ``tiles`` x ``tiles`` tiles with contrast
    limit ``clip_limit`` (OpenCV's units: multiples of the mean bin height) evens out low contrast, fading and
    vignetting before texture is measured.
    """
    import cv2

    grey = to_grey(image)
    h, w = grey.shape
    scale = long_side / max(h, w)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    grey = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
    grey8 = np.clip(grey * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return cv2.createCLAHE(clipLimit=clip_limit, tileGridSize=(tiles, tiles)).apply(grey8)


class ClassicalGlobalEmbedder:
    """CLAHE + multi-radius uniform LBP histogram, plus a weighted coarse gradient pyramid; (B, D) float32, unit norm.

    D = len(radii) * (points + 2) (the ``points + 1`` rotation-invariant uniform codes plus one bin for all
    non-uniform codes, per radius) + the pyramid's width (100 for the default 1x1 + 2x2 cells, two scales).
    """

    name = "classical-global"
    kind = "global"

    def __init__(
        self,
        *,
        long_side: int = 256,  # px: LBP-only demo AUC 0.83 at 256 and 192, 0.81 at 320 (docs/FEATURES.md)
        clip_limit: float = 4.0,  # CLAHE limit: LBP-only AUC 0.85 at 4, 0.83 at 2, 0.72 without CLAHE
        tiles: int = 8,  # CLAHE tiles per side (OpenCV default); 4 tiles gave AUC 0.79
        points: int = 8,  # LBP neighbours; 16 neighbours at radii 2/4/8 px gave AUC 0.72
        radii: tuple[int, ...] = (1, 2),  # px at long_side: fine texture; radius 4 gives 0.65, radius 8 chance
        layout_weight: float = 0.25,  # of the unit-norm layout term: demo AUC 0.84 at 0.25, 0.78 at 0.5, 0.65 at 1;
        # without it (0) the demo gives 0.86 but flat synthetic gate-vs-road images fall to 0.25 (tests)
        layout_levels: tuple[int, ...] = (1, 2),  # pyramid cells per side of the layout term
    ) -> None:
        self.long_side, self.clip_limit, self.tiles = long_side, float(clip_limit), tiles
        self.points, self.radii = points, tuple(radii)
        self.layout_weight = float(layout_weight)
        self._layout = GradientPyramidEmbedder(levels=tuple(layout_levels))
        self.dim = len(self.radii) * (points + 2) + (self._layout.dim if self.layout_weight > 0 else 0)

    def describe(self) -> dict:
        return {
            "embedder": self.name,
            "model": "rotation-invariant uniform LBP histograms (scikit-image), Hellinger-mapped",
            "weights": "none",
            "preprocess": f"grey, long side {self.long_side} px (area), CLAHE clip {self.clip_limit:g} on "
            f"{self.tiles}x{self.tiles} tiles",
            "params": {"points": self.points, "radii": list(self.radii), "layout_weight": self.layout_weight},
            "layout_term": self._layout.describe() if self.layout_weight > 0 else None,
            "version": 2,
        }

    def encode(self, images: list[np.ndarray]) -> np.ndarray:
        """RGB uint8 images (H, W, 3) -> (B, D) float32, unit norm."""
        from skimage.feature import local_binary_pattern

        bins = self.points + 2
        out = np.zeros((len(images), len(self.radii) * bins), np.float32)
        for k, im in enumerate(images):
            grey = clahe_grey(im, long_side=self.long_side, clip_limit=self.clip_limit, tiles=self.tiles)
            parts = []
            for r in self.radii:
                codes = local_binary_pattern(grey, self.points, r, method="uniform").astype(np.int64).ravel()
                parts.append(np.sqrt(np.bincount(codes, minlength=bins)[:bins] / max(codes.size, 1)))
            out[k] = np.concatenate(parts)
        out = l2_normalise(out)
        if self.layout_weight > 0:
            out = np.concatenate([out, self.layout_weight * self._layout.encode(images)], axis=1)
        return l2_normalise(out)


class GradientPyramidEmbedder:
    """Grey gradient-orientation spatial pyramid, (B, D) float32, unit norm (comparison only)."""

    name = "classical-gradient"
    kind = "global"

    def __init__(
        self,
        *,
        size: int = 192,  # px: images resized to size x size (pyramid cells then mean the same image region)
        bins: int = 9,  # unsigned orientation bins over 180 degrees (as HOG, Dalal & Triggs 2005)
        sigmas: tuple[float, ...] = (1.0, 3.0),  # px at `size`: fine texture and coarse structure
        levels: tuple[int, ...] = (1, 2, 4),  # pyramid cells per side (Lazebnik et al. 2006)
    ) -> None:
        self.size, self.bins, self.sigmas, self.levels = size, bins, tuple(sigmas), tuple(levels)
        per_scale = sum(n * n * (bins + 1) for n in self.levels)
        self.dim = per_scale * len(self.sigmas)

    def describe(self) -> dict:
        return {
            "embedder": self.name,
            "model": "grey gradient-orientation spatial pyramid",
            "weights": "none",
            "preprocess": f"grey, resize to {self.size}x{self.size}",
            "params": {"bins": self.bins, "sigmas": list(self.sigmas), "levels": list(self.levels)},
            "version": 1,
        }

    def encode(self, images: list[np.ndarray]) -> np.ndarray:
        """RGB uint8 images (H, W, 3) -> (B, D) float32, unit norm."""
        import cv2

        out = np.zeros((len(images), self.dim), np.float32)
        for k, im in enumerate(images):
            grey = cv2.resize(to_grey(im), (self.size, self.size), interpolation=cv2.INTER_AREA)
            out[k] = np.concatenate(
                [_orientation_pyramid(grey, sigma=s, bins=self.bins, levels=self.levels) for s in self.sigmas]
            )
        return l2_normalise(out)


class ClassicalPatchEncoder:
    """DAISY on the 16 x 16 patch grid of the DINOv2 crop, (B, 16, 16, D) float32, unit norm per patch."""

    name = "classical-patch"
    kind = "patch"

    def __init__(
        self,
        *,
        resize: int = 256,  # short side, px (same geometry as DINOv2)
        crop: int = 224,  # centre crop, px
        patch: int = 14,  # px per patch: 16 x 16 grid, as DINOv2 ViT-S/14
        radii: tuple[int, ...] = (10, 21),  # DAISY outer radius, px: within the patch and ~3 patches across
        dim: int = 256,  # output width after the fixed projection
        seed: int = 0,  # of the projection matrix
    ) -> None:
        self.resize, self.crop, self.patch, self.radii, self.seed = resize, crop, patch, tuple(radii), seed
        self.grid = crop // patch
        self._rings, self._hists, self._orients = 2, 8, 8  # DAISY layout: (2 * 8 + 1) * 8 = 136 values
        raw = len(self.radii) * (self._rings * self._hists + 1) * self._orients
        if dim > raw:
            raise HistsceneError(f"classical-patch dim {dim} exceeds the raw DAISY width {raw}")
        q, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((raw, raw)))
        self._proj = q[:, :dim].astype(np.float32)
        self.dim = dim

    def describe(self) -> dict:
        return {
            "embedder": self.name,
            "model": "DAISY (scikit-image) on the patch grid",
            "weights": "none",
            "preprocess": f"grey, short side {self.resize} px bicubic, centre crop {self.crop} px",
            "params": {"patch": self.patch, "radii": list(self.radii), "dim": self.dim, "seed": self.seed},
            "output": f"{self.grid}x{self.grid}x{self.dim}, L2-normalised per patch",
            "version": 1,
        }

    def _daisy_grid(self, grey: np.ndarray, radius: int) -> np.ndarray:
        from skimage.feature import daisy

        # pad so that DAISY's sample points (radius + k * step in the padded image) fall on patch centres
        pad = radius - self.patch // 2
        padded = np.pad(grey, ((pad, pad + self.patch), (pad, pad + self.patch)), mode="reflect")
        d = daisy(
            padded,
            step=self.patch,
            radius=radius,
            rings=self._rings,
            histograms=self._hists,
            orientations=self._orients,
            normalization="l1",
        )
        return d[: self.grid, : self.grid]

    def encode(self, images: list[np.ndarray]) -> np.ndarray:
        """RGB uint8 images (H, W, 3) -> (B, 16, 16, D) float32; token (i, j) describes crop patch (i, j)."""
        out = np.zeros((len(images), self.grid, self.grid, self.dim), np.float32)
        for k, im in enumerate(images):
            grey = to_grey(resize_short_center_crop(im, short=self.resize, crop=self.crop)).astype(np.float64)
            raw = np.concatenate([self._daisy_grid(grey, r) for r in self.radii], axis=-1)
            out[k] = l2_normalise(np.sqrt(np.maximum(raw, 0)).astype(np.float32) @ self._proj)
        return out
