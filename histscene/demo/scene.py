"""The demo scene: a procedural gate monument on a square, as axis-aligned boxes and planar quads (ENU metres).

The scene is fully described by its primitives (geometry, material name, material seed, epoch); textures are
regenerated from those seeds, so ``scene.json`` in the truth folder is enough to rebuild it exactly.

Face convention: a planar face is ``origin + a * u + b * v`` for ``a, b`` in [0, 1]; seen from outside,
``u`` points right and ``v`` points down (texture column along ``u``, row along ``v``), so the outward normal
is ``normalize(v x u)``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from histscene.errors import HistsceneError

SCENE_FORMAT = "histscene-demo-scene/1"
EPOCHS = ("contemporary", "historic")
PRESENT_IN = ("both", "contemporary", "historic")


@dataclass(kw_only=True)
class Primitive:
    """One object of the scene: an axis-aligned box (``lo``, ``hi``) or a quad (``origin``, ``u``, ``v``)."""

    id: str  # unique, e.g. "monument/pier-0"
    shape: str  # "box" | "quad"
    material: str  # a key of histscene.demo.textures.MATERIALS (sides of a box)
    seed: int  # texture seed of this primitive
    present_in: str = "both"  # both | contemporary | historic (structural change between the epochs)
    landmark: bool = False  # part of the monument (counted in landmark_fraction)
    top_material: str | None = None  # box top face material (default: ``material``)
    params: dict[str, Any] = field(default_factory=dict)  # material parameters
    lo: tuple[float, float, float] | None = None  # box min corner, ENU m
    hi: tuple[float, float, float] | None = None  # box max corner, ENU m
    origin: tuple[float, float, float] | None = None  # quad top-left corner seen from its front, ENU m
    u: tuple[float, float, float] | None = None  # quad right edge vector, ENU m
    v: tuple[float, float, float] | None = None  # quad down edge vector, ENU m

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in ("id", "shape", "material", "seed", "present_in", "landmark")}
        if self.top_material is not None:
            d["top_material"] = self.top_material
        if self.params:
            d["params"] = self.params
        for k in ("lo", "hi", "origin", "u", "v"):
            val = getattr(self, k)
            if val is not None:
                d[k] = [round(float(x), 6) for x in val]
        return d


@dataclass(frozen=True)
class Face:
    """A planar rectangle to render: ``origin + a u + b v``, a, b in [0, 1]; outward ``normal``."""

    prim: int  # index of the primitive in DemoScene.primitives
    index: int  # face index within the primitive (0..5 for boxes)
    origin: np.ndarray  # (3,)
    u: np.ndarray  # (3,)
    v: np.ndarray  # (3,)
    normal: np.ndarray  # (3,) unit, outward
    material: str
    seed: tuple[int, ...]  # texture seed sequence
    landmark: bool
    present_in: str
    params: dict


@dataclass
class DemoScene:
    """The primitives of the demo scene plus its lighting; ``faces`` are derived."""

    seed: int
    primitives: list[Primitive]
    sun_azimuth_deg: float = 150.0  # clockwise from north: a late-morning sun from the south-south-east
    sun_elevation_deg: float = 45.0  # high enough that every vertical face still gets some light
    faces: list[Face] = field(init=False)
    _cache: dict = field(init=False, default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        ids = [p.id for p in self.primitives]
        if len(set(ids)) != len(ids):
            dup = sorted({i for i in ids if ids.count(i) > 1})
            raise HistsceneError(f"demo scene: duplicate primitive ids {dup[:5]}")
        self.faces = [f for i, p in enumerate(self.primitives) for f in _faces_of(i, p)]

    @property
    def sun_direction(self) -> np.ndarray:
        """Unit vector towards the sun, ENU."""
        az, el = np.radians(self.sun_azimuth_deg), np.radians(self.sun_elevation_deg)
        return np.array([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)])

    def face_indices(self, epoch: str) -> np.ndarray:
        """Indices of the faces present in ``epoch`` (contemporary | historic)."""
        if epoch not in EPOCHS:
            raise HistsceneError(f"unknown epoch {epoch!r}; known: {', '.join(EPOCHS)}")
        return np.array([i for i, f in enumerate(self.faces) if f.present_in in ("both", epoch)], int)

    def to_dict(self) -> dict:
        return {
            "format": SCENE_FORMAT,
            "frame": "ENU metres about the scene origin (x east, y north, z up)",
            "face_convention": "origin + a*u + b*v, a,b in [0,1]; outward normal = normalize(v x u)",
            "seed": self.seed,
            "sun_azimuth_deg": self.sun_azimuth_deg,
            "sun_elevation_deg": self.sun_elevation_deg,
            "primitives": [p.to_dict() for p in self.primitives],
        }

    # --- obstacles for camera placement
    def footprints(self, epoch: str, min_height: float = 0.3) -> np.ndarray:
        """(N, 4) [xmin, ymin, xmax, ymax] of boxes of ``epoch`` taller than ``min_height`` above z=0.2 m."""
        out = [
            (p.lo[0], p.lo[1], p.hi[0], p.hi[1])
            for p in self.primitives
            if p.shape == "box"
            and p.present_in in ("both", epoch)
            and p.hi[2] - max(p.lo[2], 0) >= min_height
            and p.lo[2] < 30
        ]
        return np.array(out, float).reshape(-1, 4)


def _faces_of(index: int, p: Primitive) -> list[Face]:
    common = dict(prim=index, landmark=p.landmark, present_in=p.present_in, params=p.params)
    if p.shape == "quad":
        o, u, v = (np.asarray(x, float) for x in (p.origin, p.u, p.v))
        n = np.cross(v, u)
        return [
            Face(
                index=0,
                origin=o,
                u=u,
                v=v,
                normal=n / np.linalg.norm(n),
                material=p.material,
                seed=(p.seed, 0),
                **common,
            )
        ]
    if p.shape != "box":
        raise HistsceneError(f"demo scene: primitive {p.id!r} has unknown shape {p.shape!r}")
    (x0, y0, z0), (x1, y1, z1) = p.lo, p.hi
    dx, dy, dz = x1 - x0, y1 - y0, z1 - z0
    if min(dx, dy, dz) <= 0:
        raise HistsceneError(f"demo scene: box {p.id!r} has lo {p.lo} not below hi {p.hi}")
    top = p.top_material or p.material
    spec = [  # origin (top-left seen from outside), u (right), v (down), material
        ((x0, y0, z1), (dx, 0, 0), (0, 0, -dz), p.material),  # south face, normal -y
        ((x1, y1, z1), (-dx, 0, 0), (0, 0, -dz), p.material),  # north face, normal +y
        ((x0, y1, z1), (0, -dy, 0), (0, 0, -dz), p.material),  # west face, normal -x
        ((x1, y0, z1), (0, dy, 0), (0, 0, -dz), p.material),  # east face, normal +x
        ((x0, y1, z1), (dx, 0, 0), (0, -dy, 0), top),  # top face, normal +z
        ((x0, y0, z0), (dx, 0, 0), (0, dy, 0), p.material),  # bottom face, normal -z
    ]
    faces = []
    for k, (o, u, v, mat) in enumerate(spec):
        if k == 5 and z0 <= 0.01:  # resting on the ground: never visible
            continue
        o, u, v = np.array(o, float), np.array(u, float), np.array(v, float)
        n = np.cross(v, u)
        faces.append(
            Face(index=k, origin=o, u=u, v=v, normal=n / np.linalg.norm(n), material=mat, seed=(p.seed, k), **common)
        )
    return faces


# --------------------------------------------------------------------------- (de)serialisation


def load_scene(source: str | Path | dict) -> DemoScene:
    """The scene from a truth ``scene.json`` (path) or its parsed dict."""
    where = "demo scene dict"
    if not isinstance(source, dict):
        where = str(source)
        source = json.loads(Path(source).read_text())
    if source.get("format") != SCENE_FORMAT:
        raise HistsceneError(f"{where}: format {source.get('format')!r} is not {SCENE_FORMAT!r}")
    prims = []
    for i, d in enumerate(source["primitives"]):
        try:
            d = dict(d)
            for k in ("lo", "hi", "origin", "u", "v"):
                if k in d:
                    d[k] = tuple(float(x) for x in d[k])
            prims.append(Primitive(**d))
        except TypeError as err:
            raise HistsceneError(f"{where}: primitives[{i}] is malformed ({err})") from err
    return DemoScene(
        seed=int(source["seed"]),
        primitives=prims,
        sun_azimuth_deg=float(source["sun_azimuth_deg"]),
        sun_elevation_deg=float(source["sun_elevation_deg"]),
    )


# --------------------------------------------------------------------------- geometry queries


def _face_arrays(scene: DemoScene, epoch: str) -> tuple[np.ndarray, ...]:
    key = ("face_arrays", epoch)
    if key not in scene._cache:
        idx = scene.face_indices(epoch)
        o = np.stack([scene.faces[i].origin for i in idx])
        u = np.stack([scene.faces[i].u for i in idx])
        v = np.stack([scene.faces[i].v for i in idx])
        n = np.stack([scene.faces[i].normal for i in idx])
        scene._cache[key] = (o, u, v, n)
    return scene._cache[key]


def _nearest_face(scene: DemoScene, points: np.ndarray, epoch: str, chunk: int = 2048):
    points = np.asarray(points, float).reshape(-1, 3)
    o, u, v, n = _face_arrays(scene, epoch)
    uu = (u * u).sum(1)
    vv = (v * v).sum(1)
    best_d = np.empty(len(points))
    best_i = np.empty(len(points), int)
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk, None, :] - o[None]  # (P, F, 3)
        a = np.clip((p * u[None]).sum(-1) / uu, 0, 1)
        b = np.clip((p * v[None]).sum(-1) / vv, 0, 1)
        diff = p - a[..., None] * u[None] - b[..., None] * v[None]
        d = np.linalg.norm(diff, axis=-1)
        best_i[s : s + chunk] = d.argmin(1)
        best_d[s : s + chunk] = d[np.arange(len(d)), best_i[s : s + chunk]]
    return best_d, best_i, n


def point_surface_distance(scene: DemoScene, points: np.ndarray, *, epoch: str = "contemporary") -> np.ndarray:
    """Unsigned distance (metres) from each point (N, 3), ENU, to the nearest surface of ``epoch``; (N,)."""
    d, _, _ = _nearest_face(scene, points, epoch)
    return d


def near_an_edge(
    scene: DemoScene, points: np.ndarray, *, margin_m: float = 0.15, epoch: str = "contemporary", chunk: int = 2048
) -> np.ndarray:
    """Whether a face of another orientation (normals > ~25 deg apart) lies within ``margin_m`` metres of the
    nearest face's distance, for each point (N, 3) ENU; (N,) bool. There the "true normal" of a point is
    ambiguous: an edge, a corner, or overlapping primitives."""
    points = np.asarray(points, float).reshape(-1, 3)
    o, u, v, n = _face_arrays(scene, epoch)
    uu, vv = (u * u).sum(1), (v * v).sum(1)
    out = np.empty(len(points), bool)
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk, None, :] - o[None]
        a = np.clip((p * u[None]).sum(-1) / uu, 0, 1)
        b = np.clip((p * v[None]).sum(-1) / vv, 0, 1)
        d = np.linalg.norm(p - a[..., None] * u[None] - b[..., None] * v[None], axis=-1)  # (P, F)
        nearest = d.argmin(1)
        close = d <= d[np.arange(len(d)), nearest][:, None] + margin_m
        other = (n[nearest] @ n.T) < 0.9
        out[s : s + chunk] = (close & other).any(1)
    return out


def surface_normal_at(scene: DemoScene, points: np.ndarray, *, epoch: str = "contemporary") -> np.ndarray:
    """Outward unit normal (N, 3), ENU, of the nearest face of ``epoch`` to each point (N, 3)."""
    _, i, n = _nearest_face(scene, points, epoch)
    return n[i]
