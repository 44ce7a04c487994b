"""Camera processes: a contemporary phone/camera look and an old photographic process.

Every degradation strength is a (low, high) range in a kw-only dataclass, drawn per image from the seeded
generator, so a preset can tune (or switch off, with (0, 0)) each one. Geometry-changing steps (crop, resize,
paper border) return what they did so the caller can update the intrinsics exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(kw_only=True, frozen=True)
class ContemporaryProcess:
    exposure: tuple[float, float] = (0.85, 1.15)  # global gain: auto-exposure differences between shots
    white_balance: tuple[float, float] = (0.93, 1.07)  # per-channel gain: auto white balance differences
    noise_sigma: tuple[float, float] = (1.0, 3.0)  # sensor noise, std in 8-bit grey levels
    blur_sigma_px: tuple[float, float] = (0.3, 0.6)  # optics + demosaicing softness (also anti-aliases edges)


@dataclass(kw_only=True, frozen=True)
class HistoricProcess:
    sepia_probability: float = 0.5  # else plain greyscale (silver gelatin)
    blur_sigma_px: tuple[float, float] = (0.4, 1.1)  # lens softness / focus error, px at the stored size
    contrast: tuple[float, float] = (0.4, 0.7)  # tone-curve slope around mid-grey (faded prints; REGISTRATION.md)
    gamma: tuple[float, float] = (0.8, 1.3)  # tone-curve exponent
    black_level: tuple[float, float] = (0.02, 0.1)  # lifted blacks of faded prints, fraction of white
    grain_sigma: tuple[float, float] = (0.012, 0.035)  # film grain std, fraction of white
    grain_px: tuple[float, float] = (0.8, 1.6)  # grain size, px at the stored size
    vignetting: tuple[float, float] = (0.15, 0.5)  # darkening at the corners (fraction)
    dust: tuple[int, int] = (10, 60)  # specks per image
    scratches: tuple[int, int] = (0, 3)  # long thin scratches per image
    border_fraction: tuple[float, float] = (0.0, 0.05)  # paper border width per side, fraction of long side
    crop_fraction: tuple[float, float] = (0.0, 0.12)  # cropped off each side of the negative, fraction


def _u(rng, lo_hi):
    lo, hi = lo_hi
    return float(lo) if lo == hi else float(rng.uniform(lo, hi))


def contemporary_look(rgb: np.ndarray, rng: np.random.Generator, p: ContemporaryProcess) -> np.ndarray:
    """Exposure, white balance, softness, sensor noise on an (H, W, 3) uint8 render; returns uint8."""
    sigma = _u(rng, p.blur_sigma_px)
    img = cv2.GaussianBlur(rgb, (0, 0), sigma) if sigma > 0 else rgb
    gains = (_u(rng, p.exposure) * rng.uniform(p.white_balance[0], p.white_balance[1], 3)).astype(np.float32)
    img = img.astype(np.float32) * gains
    ns = _u(rng, p.noise_sigma)
    if ns > 0:
        img += np.float32(ns) * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def crop_box(rng: np.random.Generator, width: int, height: int, p: HistoricProcess) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) in pixels of the render that the print keeps."""
    l, r, t, b = (int(round(_u(rng, p.crop_fraction) * s)) for s in (width, width, height, height))
    return l, t, width - r, height - b


def _toward(value, identity, strength: float):
    """``value`` moved towards ``identity`` (no effect) by ``1 - strength``; exactly ``value`` at strength 1."""
    return value if strength == 1 else identity + strength * (value - identity)


def historic_look(
    grey: np.ndarray, rng: np.random.Generator, p: HistoricProcess, *, strength: float = 1.0
) -> np.ndarray:
    """The old photographic process on an (H, W) float32 luminance in [0, 1] at the stored size.

    Returns an (H, W, 3) uint8 image (grey or sepia-toned), before the paper border.

    ``strength`` (0..1) is how strongly the defects apply: each drawn value moves towards "no effect" (blur 0,
    contrast and gamma 1, no lifted blacks, vignetting, grain, specks or scratches, no sepia tint) by this factor;
    1 is the process as drawn, 0 an ideal monochrome print of the same view. Every random draw is the same at any
    strength, so the paper border (and with it the intrinsics) is the same too.
    """
    h, w = grey.shape
    s = float(strength)
    if not 0 <= s <= 1:
        raise ValueError(f"historic_look: strength must be in [0, 1], got {s}")
    img = grey
    sigma = _toward(_u(rng, p.blur_sigma_px), 0.0, s)
    if sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    # tone curve: gamma, low contrast about mid-grey, lifted blacks
    img = np.clip(img, 0, 1) ** _toward(_u(rng, p.gamma), 1.0, s)
    img = 0.5 + _toward(_u(rng, p.contrast), 1.0, s) * (img - 0.5)
    bl = _toward(_u(rng, p.black_level), 0.0, s)
    img = bl + (1 - bl) * img
    # vignetting
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
    img = img * (1 - _toward(_u(rng, p.vignetting), 0.0, s) * np.clip(r2 / 2, 0, 1))
    # grain: band-limited noise
    gs, gpx = _u(rng, p.grain_sigma), _u(rng, p.grain_px)
    if gs > 0:
        gh, gw = max(2, int(h / gpx)), max(2, int(w / gpx))
        g = cv2.resize(rng.standard_normal((gh, gw)).astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
        img = img + _toward(gs, 0.0, s) * g / max(float(g.std()), 1e-6)
    # dust (bright or dark specks) and scratches, drawn on a copy that is blended in by the strength
    clean, img = img, (img.copy() if s != 1 else img)
    for _ in range(int(rng.integers(p.dust[0], p.dust[1] + 1))):
        c = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        val = float(rng.choice([0.05, 0.95]))
        if rng.random() < 0.7:
            cv2.circle(img, c, int(rng.uniform(0, 2.5)), val, -1, cv2.LINE_AA)
        else:
            d = rng.normal(0, 4, 2)
            cv2.line(img, c, (int(c[0] + d[0]), int(c[1] + d[1])), val, 1, cv2.LINE_AA)
    for _ in range(int(rng.integers(p.scratches[0], p.scratches[1] + 1))):
        x = rng.uniform(0, w)
        pts = np.stack([x + np.cumsum(rng.normal(0, 1.5, 12)), np.linspace(rng.uniform(0, h / 2), h, 12)], 1)
        cv2.polylines(img, [pts.astype(np.int32)], False, float(rng.choice([0.1, 0.9])), 1, cv2.LINE_AA)
    img = np.clip(_toward(img, clean, s), 0, 1)
    if rng.random() < p.sepia_probability:
        tone = np.array([1.07, 0.92, 0.72], np.float32) * np.float32(rng.uniform(0.95, 1.05))  # R, G, B gains
        rgb = img[..., None] * _toward(tone, np.float32(1.0), s)
    else:
        rgb = np.repeat(img[..., None], 3, axis=2)
    return np.clip(rgb * 255 + 0.5, 0, 255).astype(np.uint8)


def paper_border(img: np.ndarray, rng: np.random.Generator, p: HistoricProcess) -> tuple[np.ndarray, int, int]:
    """Mount the print on paper: pads each side; returns the new image and the (left, top) offset in px."""
    h, w = img.shape[:2]
    long_side = max(h, w)
    l, r, t, b = (int(round(_u(rng, p.border_fraction) * long_side)) for _ in range(4))
    if l == r == t == b == 0:
        return img, 0, 0
    paper = np.array([0.93, 0.9, 0.82]) * 255 * rng.uniform(0.85, 1.0)
    out = np.empty((h + t + b, w + l + r, 3), np.float32)
    out[:] = paper
    noise = cv2.resize(
        rng.standard_normal((max(2, (h + t + b) // 8), max(2, (w + l + r) // 8))).astype(np.float32),
        (w + l + r, h + t + b),
    )
    out *= (1 + 0.03 * noise)[..., None]
    out[t : t + h, l : l + w] = img
    return np.clip(out, 0, 255).astype(np.uint8), l, t
