"""Procedural, non-repetitive textures for the demo scene.

SfM fails on repeated patterns, so every texture mixes a regular structure (blocks, windows, slabs) with
per-element random variation and multi-scale seeded noise, and no two faces share a texture. A material is a
function ``(rng, height_px, width_px, ppm, params) -> float32 (H, W, 3) in [0, 1]``; ``MATERIALS`` maps its
name to the function and its texture density in pixels per metre.
"""

from __future__ import annotations

import string
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from histscene.errors import HistsceneError

_LETTERS = string.ascii_uppercase + string.digits


def fractal_noise(rng: np.random.Generator, h: int, w: int, cell: float, octaves: int = 4, gain: float = 0.55):
    """Zero-mean, roughly unit-std value noise (H, W) float32: ``octaves`` octaves from ``cell`` px down.

    All octaves are summed on the grid of the finest one, then upsampled once (cubic): the cost is about one
    full-resolution resize whatever the number of octaves.
    """
    cells = [float(cell) / 2**k for k in range(octaves)]
    cells = [c for c in cells if c >= 1.5] or [1.5]
    fine = cells[-1]
    fh, fw = int(np.ceil(h / fine)) + 3, int(np.ceil(w / fine)) + 3
    acc = np.zeros((fh, fw), np.float32)
    amp, total = 1.0, 0.0
    for c in cells:
        r = c / fine
        gh, gw = int(np.ceil(fh / r)) + 2, int(np.ceil(fw / r)) + 2
        g = rng.standard_normal((gh, gw)).astype(np.float32)
        up = cv2.resize(g, (int(np.ceil(gw * r)), int(np.ceil(gh * r))), interpolation=cv2.INTER_CUBIC)
        acc += amp * up[:fh, :fw]
        total += amp * amp
        amp *= gain
    full = cv2.resize(acc, (int(np.ceil(fw * fine)), int(np.ceil(fh * fine))), interpolation=cv2.INTER_CUBIC)
    oy, ox = rng.integers(0, max(1, int(fine))), rng.integers(0, max(1, int(fine)))
    return full[oy : oy + h, ox : ox + w] / np.float32(np.sqrt(total))


def _tint(rng, base, spread):
    return np.clip(np.asarray(base, np.float32) * (1 + rng.uniform(-spread, spread, 3)).astype(np.float32), 0, 1)


def _blocks(rng, h, w, bw_px, bh_px, jitter=0.25):
    """Running-bond block ids: (row (H, W) int, col (H, W) int, dist-to-joint (H, W) px)."""
    rows = np.floor(np.arange(h) / bh_px).astype(int)
    nrows = rows.max() + 1
    offsets = rng.uniform(0, bw_px, nrows)
    widths = bw_px * rng.uniform(1 - jitter, 1 + jitter, nrows)  # each course its own block length
    x = np.arange(w)[None, :] + offsets[rows][:, None]
    col = np.floor(x / widths[rows][:, None]).astype(int)
    fx = x - col * widths[rows][:, None]
    dx = np.minimum(fx, widths[rows][:, None] - fx)
    fy = np.arange(h) - rows * bh_px
    dy = np.minimum(fy, bh_px - fy)[:, None]
    return np.broadcast_to(rows[:, None], (h, w)), col, np.minimum(dx, dy)


def _random_text(rng, n):
    return "".join(_LETTERS[i] for i in rng.integers(0, len(_LETTERS), n))


def _put_text(img, rng, text, org, scale, colour, thickness):
    """Anti-aliased text on a float image (OpenCV draws text on 8-bit images only: draw a mask, blend)."""
    font = [cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX, cv2.FONT_HERSHEY_TRIPLEX]
    face = font[rng.integers(0, 4)]
    (tw, th), base = cv2.getTextSize(text, face, scale, thickness)
    h, w = img.shape[:2]
    x0, y0 = max(0, org[0] - 2), max(0, org[1] - th - 2)
    x1, y1 = min(w, org[0] + tw + 2), min(h, org[1] + base + 2)
    if x1 <= x0 or y1 <= y0:
        return
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.putText(mask, text, (org[0] - x0, org[1] - y0), face, scale, 255, thickness, cv2.LINE_AA)
    m = (mask.astype(np.float32) / 255.0)[..., None]
    img[y0:y1, x0:x1] = img[y0:y1, x0:x1] * (1 - m) + np.asarray(colour, np.float32) * m


def stone(rng, h, w, ppm, params):
    """Ashlar masonry: courses of blocks, each with its own tint and grain, dark joints, weathering."""
    base = params.get("colour", (0.78, 0.70, 0.56))
    bw, bh = params.get("block_m", (1.2, 0.5))
    rows, cols, dist = _blocks(rng, h, w, bw * ppm, bh * ppm)
    tints = rng.uniform(0.8, 1.15, (rows.max() + 1, cols.max() + 2, 1)).astype(np.float32)
    hue = rng.uniform(0.95, 1.05, (rows.max() + 1, cols.max() + 2, 3)).astype(np.float32)
    col = np.asarray(base, np.float32) * tints[rows, cols - cols.min()] * hue[rows, cols - cols.min()]
    grain = fractal_noise(rng, h, w, max(2.0, 0.4 * ppm), 4)
    weather = fractal_noise(rng, h, w, max(4.0, 3.0 * ppm), 3)
    col = col * (1 + 0.08 * grain[..., None] + 0.12 * weather[..., None])
    joint = np.clip(dist / max(0.7, 0.03 * ppm), 0, 1)[..., None]
    col = col * (0.55 + 0.45 * joint)
    _pits(rng, col, h, w, ppm)
    return col


def _pits(rng, col, h, w, ppm, density=0.6):
    n = int(density * h * w / max(ppm, 1) ** 2 * 4) + 3
    ys, xs = rng.integers(0, h, n), rng.integers(0, w, n)
    rad = rng.uniform(0.5, max(1.0, 0.04 * ppm), n)
    shade = rng.uniform(0.5, 0.85, n)
    for y, x, r, s in zip(ys, xs, rad, shade, strict=True):
        cv2.circle(col, (int(x), int(y)), int(r), tuple(float(c) * s for c in col[y, x]), -1, cv2.LINE_AA)


def relief(rng, h, w, ppm, params):
    """Stone with carved figures: random blobs embossed under the sun (shading from their gradient)."""
    col = stone(rng, h, w, ppm, {**params, "block_m": params.get("block_m", (2.0, 1.0))})
    height = np.zeros((h, w), np.float32)
    for _ in range(int(rng.integers(12, 30) * max(1, w * h / (ppm * ppm * 40)))):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        ax = rng.uniform(0.15, 0.9) * ppm
        cv2.ellipse(
            height,
            (int(cx), int(cy)),
            (int(ax), int(ax * rng.uniform(0.3, 2.5))),
            rng.uniform(0, 180),
            0,
            360,
            float(rng.uniform(0.5, 1.0)),
            -1,
            cv2.LINE_AA,
        )
    height = cv2.GaussianBlur(height, (0, 0), max(1.0, 0.05 * ppm))
    gy, gx = np.gradient(height)
    shade = 1 + 6.0 * (gx - gy) * max(1.0, 0.05 * ppm)
    return col * np.clip(shade, 0.4, 1.6)[..., None]


def inscription(rng, h, w, ppm, params):
    """Stone band with one or two lines of large engraved letters (unique text per face)."""
    col = stone(rng, h, w, ppm, {**params, "block_m": params.get("block_m", (2.5, 1.2))})
    lines = int(rng.integers(1, 3))
    for i in range(lines):
        text = _random_text(rng, int(rng.integers(8, 16)))
        scale = 0.9 * h / lines / 30.0
        size, _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_TRIPLEX, scale, 1)
        scale *= min(1.0, 0.92 * w / max(size[0], 1))
        y = int(h * (i + 0.78) / lines)
        _put_text(col, rng, text, (int(0.04 * w), y), scale, (0.25, 0.22, 0.18), max(1, int(scale * 2)))
    return col


def bronze(rng, h, w, ppm, params):
    """Patinated bronze (statues): green-brown mottling at several scales."""
    a = fractal_noise(rng, h, w, max(3.0, 0.5 * ppm), 4)
    b = fractal_noise(rng, h, w, max(2.0, 0.15 * ppm), 3)
    dark = np.array((0.30, 0.24, 0.16), np.float32)
    green = np.array((0.35, 0.52, 0.42), np.float32)
    t = np.clip(0.5 + 0.35 * a, 0, 1)[..., None]
    return (dark * (1 - t) + green * t) * (1 + 0.25 * b[..., None])


def facade(rng, h, w, ppm, params):
    """Plastered facade: floors of windows, each window its own glass, frame, curtain and shutter state."""
    base = _tint(rng, params.get("colour", (0.85, 0.78, 0.64)), 0.15)
    col = np.empty((h, w, 3), np.float32)
    col[:] = base
    col *= 1 + 0.05 * fractal_noise(rng, h, w, max(2.0, 0.3 * ppm), 4)[..., None]
    col *= 1 + 0.10 * fractal_noise(rng, h, w, max(4.0, 4 * ppm), 3)[..., None]
    wall_h, wall_w = h / ppm, w / ppm
    ground = params.get("ground_floor_m", rng.uniform(3.8, 4.6))
    floor = rng.uniform(2.9, 3.5)
    spacing = rng.uniform(2.4, 3.4)
    win_w, win_h = rng.uniform(0.9, 1.4), rng.uniform(1.5, 2.1)
    frame = _tint(rng, rng.choice([(0.95, 0.95, 0.92), (0.35, 0.22, 0.12), (0.2, 0.3, 0.25)]), 0.1)
    n_cols = max(1, int((wall_w - 1.0) / spacing))
    margin = (wall_w - (n_cols - 1) * spacing) / 2
    z = ground + 0.8
    while z + win_h < wall_h - 0.6:  # z: bottom of the window, metres above street level
        y0 = int((wall_h - z - win_h) * ppm)
        # string course between floors
        sy = int((wall_h - z + 0.5) * ppm)
        col[max(0, sy - int(0.12 * ppm)) : sy] *= 0.85
        for c in range(n_cols):
            cx = margin + c * spacing + rng.uniform(-0.05, 0.05)
            x0 = int((cx - win_w / 2) * ppm)
            x1, y1 = x0 + int(win_w * ppm), y0 + int(win_h * ppm)
            _window(rng, col, x0, y0, x1, y1, ppm, frame)
        z += floor
    _shopfront(rng, col, h, w, ppm, ground)
    # cornice shadow at the top and a plinth at the bottom
    col[: max(1, int(0.35 * ppm))] *= 0.7
    col[h - max(1, int(0.5 * ppm)) :] *= np.array((0.8, 0.78, 0.75), np.float32)
    return col


def _window(rng, col, x0, y0, x1, y1, ppm, frame):
    h, w = col.shape[:2]
    x0, x1, y0, y1 = max(0, x0), min(w, x1), max(0, y0), min(h, y1)
    if x1 - x0 < 3 or y1 - y0 < 3:
        return
    fw = max(1, int(0.08 * ppm))
    col[y0:y1, x0:x1] = frame
    gh, gw = y1 - y0 - 2 * fw, x1 - x0 - 2 * fw
    if gh < 2 or gw < 2:
        return
    sky = np.array(rng.choice([(0.25, 0.3, 0.38), (0.45, 0.55, 0.65), (0.15, 0.16, 0.18), (0.55, 0.5, 0.45)]))
    ramp = np.linspace(rng.uniform(0.6, 1.3), rng.uniform(0.4, 1.1), gh, dtype=np.float32)[:, None, None]
    glass = sky.astype(np.float32) * ramp * (1 + 0.15 * fractal_noise(rng, gh, gw, max(2.0, 0.5 * ppm), 3))[..., None]
    state = rng.integers(0, 4)
    if state == 1:  # curtain partly drawn
        cw = int(gw * rng.uniform(0.2, 0.6))
        glass[:, :cw] = _tint(rng, rng.choice([(0.9, 0.88, 0.8), (0.7, 0.3, 0.25), (0.8, 0.75, 0.5)]), 0.1)
    elif state == 2:  # blind down to some height
        glass[: int(gh * rng.uniform(0.2, 0.9))] = _tint(rng, (0.75, 0.72, 0.65), 0.15)
    col[y0 + fw : y1 - fw, x0 + fw : x1 - fw] = glass
    mx = x0 + fw + gw // 2  # mullion
    col[y0 + fw : y1 - fw, max(0, mx - fw // 2) : mx + max(1, fw // 2)] = frame
    if rng.random() < 0.35:  # open shutters either side
        sh = _tint(rng, rng.choice([(0.25, 0.4, 0.3), (0.5, 0.35, 0.2), (0.6, 0.6, 0.6)]), 0.1)
        sw = (x1 - x0) // 2
        col[y0:y1, max(0, x0 - sw) : x0] = sh
        col[y0:y1, x1 : min(w, x1 + sw)] = sh * 0.9
    sill = min(h, y1 + max(1, int(0.1 * ppm)))
    col[y1:sill, max(0, x0 - fw) : min(w, x1 + fw)] *= 0.75


def _shopfront(rng, col, h, w, ppm, ground):
    """Ground floor: shop windows, doors and a sign band with unique lettering."""
    top = int(h - ground * ppm)
    x = int(rng.uniform(0.2, 1.0) * ppm)
    while x < w - ppm:
        sw = int(rng.uniform(2.0, 5.0) * ppm)
        x1 = min(w - 1, x + sw)
        band_y0, band_y1 = top + int(0.2 * ppm), top + int(0.9 * ppm)
        band = _tint(rng, rng.uniform(0.1, 0.9, 3), 0.2)
        col[band_y0:band_y1, x:x1] = band
        text = _random_text(rng, int(rng.integers(4, 10)))
        th = band_y1 - band_y0
        scale = th / 30.0
        size, _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_DUPLEX, scale, 1)
        scale *= min(1.0, 0.9 * (x1 - x) / max(size[0], 1))
        fg = tuple(float(c) for c in (1 - band) * rng.uniform(0.7, 1.0))
        _put_text(col, rng, text, (x + int(0.1 * ppm), band_y1 - int(0.2 * th)), scale, fg, max(1, int(scale * 2)))
        y0, y1 = top + int(1.2 * ppm), h - int(0.4 * ppm)
        if rng.random() < 0.3:  # a door
            dw = int(1.1 * ppm)
            col[y0:y1, x : x + dw] = _tint(rng, (0.3, 0.2, 0.12), 0.3)
            x += dw + int(0.3 * ppm)
        if y1 - y0 > 2 and x1 - x > 2:
            _window(rng, col, x, y0, x1, y1, ppm, _tint(rng, (0.2, 0.2, 0.2), 0.3))
            if rng.random() < 0.6:  # a poster in the shop window
                _poster_into(rng, col, x + int(0.3 * ppm), y0 + int(0.3 * ppm), int(0.8 * ppm), int(1.1 * ppm))
        x = x1 + int(rng.uniform(0.4, 1.2) * ppm)


def _poster_into(rng, col, x, y, pw, ph):
    h, w = col.shape[:2]
    if x + pw >= w or y + ph >= h or pw < 4 or ph < 4:
        return
    col[y : y + ph, x : x + pw] = poster(rng, ph, pw, 0, {})


def poster(rng, h, w, ppm, params):
    """A bill or sign: coloured ground, random shapes and several lines of random lettering."""
    img = np.empty((h, w, 3), np.float32)
    img[:] = rng.uniform(0.2, 1.0, 3)
    for _ in range(int(rng.integers(2, 6))):
        c = tuple(float(v) for v in rng.uniform(0, 1, 3))
        if rng.random() < 0.5:
            cv2.circle(
                img,
                (int(rng.uniform(0, w)), int(rng.uniform(0, h))),
                int(rng.uniform(0.05, 0.3) * w),
                c,
                -1,
                cv2.LINE_AA,
            )
        else:
            p0 = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
            cv2.rectangle(
                img, p0, (p0[0] + int(rng.uniform(0.1, 0.5) * w), p0[1] + int(rng.uniform(0.05, 0.3) * h)), c, -1
            )
    n_lines = int(rng.integers(2, 6))
    for i in range(n_lines):
        text = _random_text(rng, int(rng.integers(3, 9)))
        scale = max(0.2, h / n_lines / 40.0)
        size, _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        scale *= min(1.0, 0.9 * w / max(size[0], 1))
        fg = tuple(float(v) for v in rng.uniform(0, 1, 3) * rng.choice([0.2, 1.0]))
        _put_text(img, rng, text, (int(0.05 * w), int(h * (i + 0.8) / n_lines)), scale, fg, max(1, int(scale * 2.5)))
    return img


def paving(rng, h, w, ppm, params):
    """Stone slabs of varying length per row, each slab its own tone, with joints, stains and wear."""
    base = params.get("colour", (0.62, 0.60, 0.56))
    sw, sh = params.get("slab_m", (0.9, 0.6))
    rows, cols, dist = _blocks(rng, h, w, sw * ppm, sh * ppm, jitter=0.4)
    tints = rng.uniform(0.75, 1.2, (rows.max() + 1, cols.max() + 2, 1)).astype(np.float32)
    tints = tints * rng.uniform(0.95, 1.05, (rows.max() + 1, cols.max() + 2, 3)).astype(np.float32)
    col = np.asarray(base, np.float32) * tints[rows, cols - cols.min()]
    col = col * (1 + 0.07 * fractal_noise(rng, h, w, max(2.0, 0.25 * ppm), 3)[..., None])
    col = col * (1 + 0.15 * fractal_noise(rng, h, w, max(4.0, 5 * ppm), 3)[..., None])
    col = col * (0.5 + 0.5 * np.clip(dist / max(0.7, 0.02 * ppm), 0, 1))[..., None]
    _stains(rng, col, h, w, ppm)
    return col


def _stains(rng, col, h, w, ppm):
    n = int(rng.integers(2, 6) * max(1.0, h * w / (ppm * ppm * 50)))
    for _ in range(n):
        cv2.ellipse(
            col,
            (int(rng.uniform(0, w)), int(rng.uniform(0, h))),
            (int(rng.uniform(0.1, 0.8) * ppm) + 1, int(rng.uniform(0.1, 0.8) * ppm) + 1),
            rng.uniform(0, 180),
            0,
            360,
            tuple(float(c) for c in col[h // 2, w // 2] * rng.uniform(0.6, 0.9)),
            -1,
            cv2.LINE_AA,
        )


def asphalt(rng, h, w, ppm, params):
    """Road surface: speckled dark grey, repair patches, cracks and worn, irregular lane markings."""
    col = np.empty((h, w, 3), np.float32)
    col[:] = _tint(rng, (0.28, 0.28, 0.29), 0.1)
    col *= 1 + 0.18 * fractal_noise(rng, h, w, max(2.0, 0.2 * ppm), 3)[..., None]
    col *= 1 + 0.2 * fractal_noise(rng, h, w, max(4.0, 4 * ppm), 3)[..., None]
    for _ in range(int(rng.integers(1, 4))):  # patches
        x0, y0 = int(rng.uniform(0, w)), int(rng.uniform(0, h))
        cv2.rectangle(
            col,
            (x0, y0),
            (x0 + int(rng.uniform(0.5, 3) * ppm), y0 + int(rng.uniform(0.5, 3) * ppm)),
            tuple(float(v) for v in col[y0 % h, x0 % w] * rng.uniform(0.7, 1.3)),
            -1,
        )
    for _ in range(int(rng.integers(3, 10))):  # cracks
        pts = np.cumsum(rng.normal(0, 0.3 * ppm, (int(rng.integers(4, 12)), 2)), 0) + rng.uniform(0, (w, h))
        cv2.polylines(col, [pts.astype(np.int32)], False, (0.12, 0.12, 0.12), 1, cv2.LINE_AA)
    axis = params.get("marking_axis")  # "u" or "v": a dashed centre line along that texture axis
    if axis is not None:
        pos = 0.5 + rng.uniform(-0.03, 0.03)
        length = (w if axis == "u" else h) / ppm
        s = rng.uniform(0, 3)
        while s < length:
            dash = rng.uniform(2.0, 3.5)
            a0, a1 = int(s * ppm), int(min(length, s + dash) * ppm)
            half = max(1, int(0.07 * ppm))
            c = tuple(float(v) for v in (0.85, 0.85, 0.8) * rng.uniform(0.6, 1.0, 1))
            if axis == "u":
                cv2.rectangle(col, (a0, int(pos * h) - half), (a1, int(pos * h) + half), c, -1)
            else:
                cv2.rectangle(col, (int(pos * w) - half, a0), (int(pos * w) + half, a1), c, -1)
            s += dash + rng.uniform(2.5, 5.0)
    return col


def roof(rng, h, w, ppm, params):
    """Flat or tiled roof seen from above: tar / zinc tones with vents and chimneys."""
    col = np.empty((h, w, 3), np.float32)
    col[:] = _tint(rng, rng.choice([(0.45, 0.3, 0.25), (0.4, 0.42, 0.45), (0.3, 0.3, 0.3)]), 0.15)
    col *= 1 + 0.15 * fractal_noise(rng, h, w, max(2.0, 0.5 * ppm), 4)[..., None]
    for _ in range(int(rng.integers(2, 8))):
        x0, y0 = int(rng.uniform(0, w)), int(rng.uniform(0, h))
        s = int(rng.uniform(0.5, 1.5) * ppm)
        cv2.rectangle(col, (x0, y0), (x0 + s, y0 + s), tuple(float(v) for v in rng.uniform(0.2, 0.7, 3)), -1)
    return col


def painted_metal(rng, h, w, ppm, params):
    """Painted metal (poles, benches, frames): one colour, scuffs and rust spots."""
    col = np.empty((h, w, 3), np.float32)
    col[:] = _tint(rng, params.get("colour", (0.15, 0.25, 0.2)), 0.1)
    col *= 1 + 0.2 * fractal_noise(rng, h, w, max(2.0, 0.1 * ppm), 3)[..., None]
    _pits(rng, col, h, w, ppm, density=0.3)
    return col


def car_body(rng, h, w, ppm, params):
    """Car paint: body colour, a dark window band on the upper half, wheels at the bottom, a number plate."""
    col = np.empty((h, w, 3), np.float32)
    col[:] = np.asarray(params.get("colour", (0.6, 0.1, 0.1)), np.float32)
    col *= 1 + 0.08 * fractal_noise(rng, h, w, max(2.0, 0.3 * ppm), 3)[..., None]
    col *= np.linspace(1.2, 0.8, h, dtype=np.float32)[:, None, None]  # sky reflection on top, darker below
    if params.get("cabin"):
        col[int(0.15 * h) : int(0.85 * h), int(0.08 * w) : int(0.92 * w)] = (0.12, 0.14, 0.17)
        col[int(0.15 * h) : int(0.85 * h), int(0.08 * w) : int(0.92 * w)] *= (
            1 + 0.5 * np.linspace(0.8, 0, int(0.85 * h) - int(0.15 * h), dtype=np.float32)[:, None, None]
        )
    else:
        for fx in (0.2, 0.8):
            cv2.circle(col, (int(fx * w), h), int(0.33 * ppm), (0.05, 0.05, 0.05), -1, cv2.LINE_AA)
        if w < 2.2 * ppm:  # front / back: number plate with unique characters
            pw, ph = int(0.5 * ppm), int(0.12 * ppm) + 2
            x0, y0 = w // 2 - pw // 2, int(0.55 * h)
            cv2.rectangle(col, (x0, y0), (x0 + pw, y0 + ph), (0.95, 0.95, 0.9), -1)
            _put_text(col, rng, _random_text(rng, 6), (x0 + 1, y0 + ph - 1), ph / 30.0, (0.05, 0.05, 0.05), 1)
    return col


def foliage(rng, h, w, ppm, params):
    """Tree crown: clumps of greens at several scales with dark gaps."""
    a = fractal_noise(rng, h, w, max(3.0, 0.8 * ppm), 4)
    b = fractal_noise(rng, h, w, max(2.0, 0.12 * ppm), 3)
    green = _tint(rng, (0.22, 0.38, 0.16), 0.2)
    col = green * (1 + 0.35 * a[..., None] + 0.25 * b[..., None])
    return np.where((a + 0.5 * b)[..., None] < -1.0, green * 0.3, col)


def bark(rng, h, w, ppm, params):
    """Tree trunk: vertical streaks of browns."""
    n = fractal_noise(rng, h, max(4, w // 4), max(2.0, 0.2 * ppm), 3)
    n = cv2.resize(n, (w, h), interpolation=cv2.INTER_LINEAR)
    return _tint(rng, (0.32, 0.25, 0.18), 0.1) * (1 + 0.3 * n[..., None])


def water(rng, h, w, ppm, params):
    """Fountain basin water: grey-blue with ripples and glints."""
    a = fractal_noise(rng, h, w, max(2.0, 0.3 * ppm), 4)
    col = np.array((0.32, 0.42, 0.48), np.float32) * (1 + 0.3 * a[..., None])
    return np.where(a[..., None] > 1.6, np.float32(0.9), col)


def glass_panel(rng, h, w, ppm, params):
    """Bus-shelter glass: light, with an advertising poster in it."""
    col = np.empty((h, w, 3), np.float32)
    col[:] = (0.55, 0.62, 0.66)
    col *= 1 + 0.1 * fractal_noise(rng, h, w, max(2.0, 0.5 * ppm), 3)[..., None]
    ph, pw = int(0.75 * h), int(0.6 * w)
    if ph > 4 and pw > 4:
        y0, x0 = int(0.1 * h), int(0.2 * w)
        col[y0 : y0 + ph, x0 : x0 + pw] = poster(rng, ph, pw, ppm, {})
    return col


@dataclass(frozen=True)
class MaterialSpec:
    make: Callable[..., np.ndarray]  # (rng, h, w, ppm, params) -> (H, W, 3) float in [0, 1]
    ppm: float  # texture pixels per metre at texture_scale 1 (about the finest the default views resolve)


MATERIALS: dict[str, MaterialSpec] = {
    "stone": MaterialSpec(stone, 40.0),  # the monument: the most-viewed surface gets the finest texture
    "relief": MaterialSpec(relief, 40.0),
    "inscription": MaterialSpec(inscription, 40.0),
    "bronze": MaterialSpec(bronze, 32.0),
    "facade": MaterialSpec(facade, 16.0),  # buildings are 20-60 m from most cameras
    "poster": MaterialSpec(poster, 64.0),  # small, close, text-heavy
    "paving": MaterialSpec(paving, 20.0),  # seen at grazing angles: coarser is enough
    "asphalt": MaterialSpec(asphalt, 16.0),
    "roof": MaterialSpec(roof, 8.0),  # only elevated views see roofs, from afar
    "metal": MaterialSpec(painted_metal, 40.0),
    "car": MaterialSpec(car_body, 40.0),
    "foliage": MaterialSpec(foliage, 24.0),
    "bark": MaterialSpec(bark, 40.0),
    "water": MaterialSpec(water, 24.0),
    "glass": MaterialSpec(glass_panel, 48.0),
}


def make_texture(
    material: str,
    seed: tuple[int, ...],
    width_m: float,
    height_m: float,
    params: dict,
    *,
    scale: float = 1.0,
    max_px: int = 2048,
) -> np.ndarray:
    """The texture of one face, float32 (H, W, 3) in [0, 1]; deterministic in ``seed``."""
    if material not in MATERIALS:
        raise HistsceneError(f"unknown demo material {material!r}; known: {', '.join(MATERIALS)}")
    spec = MATERIALS[material]
    ppm = spec.ppm * scale
    ppm = min(ppm, max_px / max(width_m, height_m, 1e-6))
    w = int(np.clip(round(width_m * ppm), 4, max_px))
    h = int(np.clip(round(height_m * ppm), 4, max_px))
    rng = np.random.default_rng(list(seed))
    tex = spec.make(rng, h, w, ppm, params)
    return np.clip(tex, 0.0, 1.0).astype(np.float32)
