"""Classical offline substitutes for the learned embedders (no weights needed, deterministic).

They are used automatically, with a warning, when CLIP or DINOv2 weights are not available, and every
output made with them records ``embedder_used`` and ``fallback: true``. Both work on grey images so that the
colour difference between historic and contemporary photographs does not dominate.

- ``classical-global``: a spatial pyramid (1x1, 2x2, 4x4 cells) of magnitude-weighted, unsigned gradient
  orientation histograms at two gradient scales, Hellinger-mapped, plus the share of gradient energy per
  cell, on the image resized to a square; L2-normalised.
- ``classical-patch``: DAISY descriptors at two radii, centred on the 16 x 16 patch grid of the DINOv2 crop
  (short side 256 px, centre crop 224 px, 14 px patches), concatenated, projected to a fixed width with a
  seeded orthonormal matrix and L2-normalised per patch.
"""

from __future__ import annotations

import numpy as np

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


class ClassicalGlobalEmbedder:
    """Grey gradient-orientation spatial pyramid, (B, D) float32, unit norm."""

    name = "classical-global"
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
            raise ValueError(f"classical-patch dim {dim} exceeds the raw DAISY width {raw}")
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
