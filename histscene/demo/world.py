"""The demo world: a triumphal gate at the ENU origin on a paved square, streets, buildings, furniture.

Geometry (ENU metres, z up): the gate spans x in [-13, 13], its two fronts face south (-y) and north (+y);
the square is open for |x| < 42, |y| < 36; four streets 12 m wide leave it along the axes. Objects that
exist only in one epoch carry ``present_in`` = ``historic`` or ``contemporary``.
"""

from __future__ import annotations

import numpy as np

from histscene.demo.scene import DemoScene, Primitive

SQUARE_HALF = (42.0, 36.0)  # open square half-extent along x (east) and y (north), metres
STREET_HALF = 6.0  # half width of the four streets, metres
BLOCK_DEPTH = 16.0  # depth of the building rows around the square, metres
STREET_END = 100.0  # distance of the building that closes each street, metres
MONUMENT_BOUNDS = ((-13.0, -4.0, 0.0), (13.0, 4.0, 21.5))  # ENU box enclosing the landmark


class _Builder:
    def __init__(self, seed: int):
        self.rng = np.random.default_rng([seed, 7])
        self.prims: list[Primitive] = []
        self.counts: dict[str, int] = {}

    def _id(self, group: str) -> str:
        k = self.counts.get(group, 0)
        self.counts[group] = k + 1
        return f"{group}-{k:03d}"

    def box(self, group, lo, hi, material, *, present_in="both", landmark=False, top=None, **params):
        self.prims.append(
            Primitive(
                id=self._id(group),
                shape="box",
                material=material,
                seed=int(self.rng.integers(2**31)),
                present_in=present_in,
                landmark=landmark,
                top_material=top,
                params=params,
                lo=tuple(float(x) for x in lo),
                hi=tuple(float(x) for x in hi),
            )
        )

    def quad(self, group, origin, u, v, material, *, present_in="both", landmark=False, **params):
        self.prims.append(
            Primitive(
                id=self._id(group),
                shape="quad",
                material=material,
                seed=int(self.rng.integers(2**31)),
                present_in=present_in,
                landmark=landmark,
                params=params,
                origin=tuple(float(x) for x in origin),
                u=tuple(float(x) for x in u),
                v=tuple(float(x) for x in v),
            )
        )


def _monument(b: _Builder) -> None:
    g, sand = "monument", {"colour": (0.80, 0.72, 0.57)}
    kw = dict(landmark=True)
    b.box(g, (-13, -4, 0), (13, 4, 1.0), "stone", **kw, block_m=(1.6, 0.5), **sand)  # plinth
    for i, xc in enumerate((-10.5, -3.5, 3.5, 10.5)):  # four piers, passages 4 m wide between them
        b.box(g, (xc - 1.5, -3, 1.0), (xc + 1.5, 3, 12.0), "relief" if i % 3 == 0 else "stone", **kw, **sand)
        for side in (-1, 1):  # a column in front of each pier face
            y0 = -3.8 if side < 0 else 3.0
            b.box(
                g,
                (xc - 0.45, y0, 1.0),
                (xc + 0.45, y0 + 0.8, 11.4),
                "stone",
                **kw,
                block_m=(0.9, 0.7),
                colour=(0.86, 0.8, 0.68),
            )
    for x0, x1 in ((-9, -5), (-2, 2), (5, 9)):  # lintels over the passages (passage height 8 m)
        b.box(g, (x0, -3, 9.0), (x1, 3, 12.0), "relief", **kw, **sand)
    b.box(g, (-12.5, -3.5, 12.0), (12.5, 3.5, 14.5), "inscription", **kw, **sand)  # entablature
    b.box(g, (-13.2, -4.2, 14.5), (13.2, 4.2, 15.2), "stone", **kw, block_m=(2.0, 0.7), colour=(0.7, 0.63, 0.5))
    b.box(g, (-6.5, -2.6, 15.2), (6.5, 2.6, 18.0), "relief", **kw, **sand)  # attic
    # a sculpture group on the attic, bronze, as a cluster of boxes of varied sizes
    for k in range(7):
        x = -4.5 + 1.5 * k + b.rng.uniform(-0.3, 0.3)
        hgt = b.rng.uniform(1.8, 3.4)
        w = b.rng.uniform(0.7, 1.3)
        b.box(g, (x - w / 2, -1.2, 18.0), (x + w / 2, 1.2, 18.0 + hgt), "bronze", **kw)
    b.box(g, (-1.0, -0.8, 20.0), (1.0, 0.8, 21.5), "bronze", **kw)
    for x in (-8.0, 8.0):  # statues on pedestals in front of the south face
        b.box(g, (x - 1.2, -9.2, 0), (x + 1.2, -6.8, 2.6), "stone", **kw, block_m=(1.2, 0.65))
        b.box(g, (x - 0.6, -8.6, 2.6), (x + 0.6, -7.4, 5.2), "bronze", **kw)


def _row(b: _Builder, axis: str, a0: float, a1: float, c0: float, c1: float, front: str) -> None:
    """A row of buildings along ``axis`` from a0 to a1, occupying c0..c1 on the other axis."""
    a = a0
    while a < a1 - 3:
        w = min(a1 - a, b.rng.uniform(9, 17))
        hgt = b.rng.uniform(11, 22)
        colour = tuple(float(x) for x in b.rng.uniform((0.55, 0.5, 0.4), (0.95, 0.9, 0.85)))
        if axis == "x":
            lo, hi = (a, c0, 0), (a + w, c1, hgt)
        else:
            lo, hi = (c0, a, 0), (c1, a + w, hgt)
        b.box("building", lo, hi, "facade", top="roof", colour=colour)
        a += w


def _buildings(b: _Builder) -> None:
    sx, sy, s, d, e = SQUARE_HALF[0], SQUARE_HALF[1], STREET_HALF, BLOCK_DEPTH, STREET_END
    for sign in (-1, 1):
        # around the square: north/south rows span x, east/west rows span y
        y0, y1 = sorted((sign * sy, sign * (sy + d)))
        _row(b, "x", -sx - d, -s, y0, y1, "")
        _row(b, "x", s, sx + d, y0, y1, "")
        x0, x1 = sorted((sign * sx, sign * (sx + d)))
        _row(b, "y", -sy, -s, x0, x1, "")
        _row(b, "y", s, sy, x0, x1, "")
        # along the north/south streets (both sides), then the building closing the street
        lo, hi = sorted((sign * (sy + d), sign * e))
        _row(b, "y", lo, hi, -s - d, -s, "")
        _row(b, "y", lo, hi, s, s + d, "")
        yc0, yc1 = sorted((sign * e, sign * (e + d)))
        b.box("building", (-s - d, yc0, 0), (s + d, yc1, b.rng.uniform(14, 24)), "facade", top="roof")
        # along the east/west streets
        lo, hi = sorted((sign * (sx + d), sign * e))
        _row(b, "x", lo, hi, -s - d, -s, "")
        _row(b, "x", lo, hi, s, s + d, "")
        xc0, xc1 = sorted((sign * e, sign * (e + d)))
        b.box("building", (xc0, -s - d, 0), (xc1, s + d, b.rng.uniform(14, 24)), "facade", top="roof")


def _ground(b: _Builder) -> None:
    """Ground tiles (quads facing up): paving on the square, asphalt on the streets, never under buildings."""
    sx, sy, s, e = SQUARE_HALF[0], SQUARE_HALF[1], STREET_HALF, STREET_END
    lines = sorted({*range(-100, 101, 10), -sx, sx, -sy, sy, -s, s})
    for i in range(len(lines) - 1):
        for j in range(len(lines) - 1):
            x0, x1, y0, y1 = lines[i], lines[i + 1], lines[j], lines[j + 1]
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            in_square = abs(cx) < sx and abs(cy) < sy
            in_ns_street = abs(cx) < s and abs(cy) < e
            in_ew_street = abs(cy) < s and abs(cx) < e
            if not (in_square or in_ns_street or in_ew_street):
                continue
            origin, u, v = (x0, y1, 0.0), (x1 - x0, 0, 0), (0, -(y1 - y0), 0)
            if in_square:
                b.quad("ground", origin, u, v, "paving")
            else:
                b.quad("ground", origin, u, v, "asphalt", marking_axis="v" if in_ns_street else "u")


def _furniture(b: _Builder) -> None:
    sx, sy = SQUARE_HALF
    rng = b.rng
    # lamp posts around the square (both epochs), trees along its edges
    for k in range(16):
        ang = 2 * np.pi * (k + 0.5) / 16
        x, y = 30 * np.cos(ang), 26 * np.sin(ang)
        b.box("lamp", (x - 0.1, y - 0.1, 0), (x + 0.1, y + 0.1, 5.0), "metal")
        b.box("lamp", (x - 0.3, y - 0.3, 5.0), (x + 0.3, y + 0.3, 5.6), "metal", colour=(0.2, 0.2, 0.2))
    for k in range(10):
        x = -sx + 4 + k * (2 * sx - 8) / 9 + rng.uniform(-1, 1)
        for y in (-sy + 3.0, sy - 3.0):
            if abs(x) < 8:
                continue
            b.box("tree", (x - 0.2, y - 0.2, 0), (x + 0.2, y + 0.2, 3.0), "bark")
            r = rng.uniform(1.5, 2.3)
            b.box("tree", (x - r, y - r, 3.0), (x + r, y + r, 3.0 + rng.uniform(2.5, 4.0)), "foliage")
    for k in range(8):  # benches
        ang = 2 * np.pi * (k + 0.25) / 8
        x, y = 22 * np.cos(ang), 19 * np.sin(ang)
        b.box("bench", (x - 0.9, y - 0.3, 0.0), (x + 0.9, y + 0.3, 0.5), "metal", colour=(0.4, 0.28, 0.15))

    # --- contemporary only: parked cars, a bus shelter, modern signs, bins
    for k in range(14):
        street = k % 4
        along = rng.uniform(45, 92)
        side = rng.choice([-1, 1]) * 4.4
        colour = tuple(float(c) for c in rng.uniform(0.05, 0.95, 3))
        ln, wd = rng.uniform(3.8, 4.8), 1.8
        if street < 2:  # north / south street: cars along y
            cx, cy = side, along * (1 if street == 0 else -1)
            lo, hi = (cx - wd / 2, cy - ln / 2), (cx + wd / 2, cy + ln / 2)
        else:
            cx, cy = along * (1 if street == 2 else -1), side
            lo, hi = (cx - ln / 2, cy - wd / 2), (cx + ln / 2, cy + wd / 2)
        b.box("car", (*lo, 0.2), (*hi, 1.0), "car", present_in="contemporary", colour=colour)
        shrink = 0.4
        b.box(
            "car",
            (lo[0] + shrink * (street >= 2) + 0.1, lo[1] + shrink * (street < 2) + 0.1, 1.0),
            (hi[0] - shrink * (street >= 2) - 0.1, hi[1] - shrink * (street < 2) - 0.1, 1.5),
            "car",
            present_in="contemporary",
            colour=colour,
            cabin=True,
        )
    for k in range(6):  # cars parked along the square's east and west edges
        x = (sx - 3.0) * (1 if k % 2 else -1)
        y = -20 + 8 * (k // 2) + rng.uniform(-1, 1)
        colour = tuple(float(c) for c in rng.uniform(0.05, 0.95, 3))
        b.box("car", (x - 0.9, y - 2.2, 0.2), (x + 0.9, y + 2.2, 1.0), "car", present_in="contemporary", colour=colour)
        b.box(
            "car",
            (x - 0.8, y - 1.4, 1.0),
            (x + 0.8, y + 1.2, 1.5),
            "car",
            present_in="contemporary",
            colour=colour,
            cabin=True,
        )
    cur = dict(present_in="contemporary")
    b.box("shelter", (-20, -33.5, 0), (-14, -33.3, 2.5), "glass", **cur)  # bus shelter back wall
    b.box("shelter", (-20.2, -33.5, 2.5), (-13.8, -31.5, 2.7), "metal", colour=(0.6, 0.6, 0.62), **cur)
    b.box("shelter", (-20, -33.3, 0), (-19.9, -31.6, 2.5), "glass", **cur)
    for k in range(8):  # modern signs: pole + panel with lettering
        ang = 2 * np.pi * (k + 0.6) / 8
        x, y = 35 * np.cos(ang), 31 * np.sin(ang)
        b.box("sign", (x - 0.05, y - 0.05, 0), (x + 0.05, y + 0.05, 2.6), "metal", colour=(0.5, 0.5, 0.5), **cur)
        b.box("sign", (x - 0.45, y - 0.04, 2.0), (x + 0.45, y + 0.04, 2.9), "poster", **cur)
    for _ in range(6):
        x, y = rng.uniform(-35, 35), rng.choice([-1, 1]) * rng.uniform(12, 30)
        b.box("bin", (x - 0.3, y - 0.3, 0), (x + 0.3, y + 0.3, 1.0), "metal", colour=(0.1, 0.3, 0.15), **cur)

    # --- historic only: kiosk, fountain, advertising columns, tram poles and wires
    old = dict(present_in="historic")
    b.box("kiosk", (22, 16, 0), (25.5, 19.5, 2.8), "poster", **old)
    b.box("kiosk", (21.5, 15.5, 2.8), (26, 20, 3.3), "metal", colour=(0.2, 0.35, 0.25), **old)
    b.box("fountain", (-3.5, -25.5, 0), (3.5, -18.5, 0.8), "stone", block_m=(1.0, 0.4), **old)
    b.quad("fountain", (-3.2, -18.8, 0.7), (6.4, 0, 0), (0, -6.4, 0), "water", **old)
    b.box("fountain", (-0.6, -22.6, 0.7), (0.6, -21.4, 3.2), "stone", block_m=(0.6, 0.5), **old)
    b.box("fountain", (-1.6, -23.6, 3.2), (1.6, -20.4, 3.6), "bronze", **old)
    for x, y in ((-25, 18), (30, -16), (-30, -20)):
        b.box("column", (x - 0.6, y - 0.6, 0), (x + 0.6, y + 0.6, 3.2), "poster", **old)
    for k in range(8):  # tram poles along the north-south axis through the square, with a wire
        y = -90 + k * 24 + rng.uniform(-2, 2)
        for x in (-4.5, 4.5):
            if abs(y) < 12:
                continue
            b.box("tram", (x - 0.12, y - 0.12, 0), (x + 0.12, y + 0.12, 7.5), "metal", colour=(0.15, 0.15, 0.13), **old)
        if abs(y) >= 12:
            b.box("tram", (-4.5, y - 0.05, 7.0), (4.5, y + 0.05, 7.12), "metal", colour=(0.1, 0.1, 0.1), **old)
    for x in (-0.8, 0.8):  # the overhead wires themselves (stopped short of the gate)
        b.box("tram", (x - 0.04, -90, 6.9), (x + 0.04, -12, 6.98), "metal", colour=(0.1, 0.1, 0.1), **old)
        b.box("tram", (x - 0.04, 12, 6.9), (x + 0.04, 90, 6.98), "metal", colour=(0.1, 0.1, 0.1), **old)
    for _ in range(3):  # horse-drawn carts
        x, y = rng.uniform(-30, 30), rng.choice([-1, 1]) * rng.uniform(15, 30)
        b.box("cart", (x - 1.0, y - 0.7, 0.4), (x + 1.0, y + 0.7, 1.5), "metal", colour=(0.35, 0.25, 0.15), **old)


def build_scene(seed: int = 0) -> DemoScene:
    """The demo scene for ``seed`` (layout fixed, sizes/colours/textures seeded)."""
    b = _Builder(seed)
    _monument(b)
    _buildings(b)
    _ground(b)
    _furniture(b)
    return DemoScene(seed=seed, primitives=b.prims)
