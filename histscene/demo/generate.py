"""Generate the demo images at known poses: contemporary street-level shots and old photographs.

Everything derives from ``(preset, seed)``: the same pair gives byte-identical images and truth. Poses are
``cam_from_world`` in the scene's ENU frame (metres), OpenCV camera axes, quaternions (w, x, y, z).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from tqdm import tqdm

from histscene.demo.photo import (
    ContemporaryProcess,
    HistoricProcess,
    contemporary_look,
    historic_look,
    paper_border,
)
from histscene.demo.render import render_view
from histscene.demo.scene import DemoScene
from histscene.demo.world import MONUMENT_BOUNDS, SQUARE_HALF, STREET_END, STREET_HALF, build_scene
from histscene.errors import HistsceneError
from histscene.geometry import Pose, enu_to_geodetic, look_at_cam_from_world
from histscene.io import sha256_file
from histscene.layout import SceneLayout, atomic_path, read_json, write_json, write_parquet

log = logging.getLogger(__name__)

TRUTH_COLUMNS = [
    "image_id", "role", "qw", "qx", "qy", "qz", "tx", "ty", "tz", "width", "height", "fx", "fy", "cx", "cy",
    "sees_landmark", "landmark_fraction", "kind", "sha256",
]  # fmt: skip


@dataclass(kw_only=True, frozen=True)
class DemoPreset:
    """How many images, of which kinds, at what size and with what degradations."""

    n_contemporary: int = 100  # issue: ~100 contemporary street-level images
    n_historic: int = 40  # issue: ~40 historic images
    contemporary_size: tuple[int, int] = (640, 480)  # (width, height) px: a downscaled phone image
    contemporary_hfov_deg: tuple[float, float] = (55.0, 72.0)  # horizontal field of view of phones / action cams
    camera_height_m: tuple[float, float] = (1.5, 2.0)  # hand-held / head-mounted street-level rigs
    distractor_fraction: float = 0.17  # issue: 15-20 % of contemporary views face away from the landmark
    # distractors come as a walker turning away, as in a street-level sequence: one "turn" view that still sees
    # the monument's edge, then this many distractors, each a step further and turned further away, so they
    # overlap their neighbours (an isolated view of an unseen facade cannot be placed by any SfM); 0: isolated
    # distractor views facing away, which no SfM can register
    distractor_chain: int = 2
    turn_offsets_deg: tuple[float, ...] = (38.0, 70.0, 95.0)  # heading away from the monument per chain member
    street_fraction: float = 0.25  # of the other contemporary views: along the streets rather than the square
    ring_radius_m: tuple[float, float] = (14.0, 36.0)  # square views: distance from the monument centre
    ring_arc_deg: tuple[float, float] = (0.0, 360.0)  # square views: bearings covered (ENU angle from east, CCW)
    historic_arc_deg: tuple[float, float] = (0.0, 360.0)  # historic square/elevated views: bearings covered
    gps_sigma_h_m: float = 2.5  # issue: horizontal GPS noise of phones, std per axis
    gps_sigma_v_m: float = 5.0  # issue: GPS altitude noise, std
    focal_error: float = 0.03  # EXIF focal length relative error, std (a few %)
    historic_long_side: tuple[int, int] = (400, 900)  # issue: low-resolution scans, px of the long side
    historic_hfov_deg: tuple[float, float] = (30.0, 70.0)  # unknown, varied lenses and crops
    historic_kinds: tuple[tuple[str, float], ...] = (
        ("square", 0.45),  # ground level on the square: overlaps the contemporary ring
        ("elevated", 0.25),  # from windows / roofs, 5-25 m up
        ("distant", 0.15),  # far down the streets with long lenses
        ("central", 0.15),  # close to the gate, where no contemporary image stands
    )
    historic_years: tuple[int, int] = (1875, 1955)  # before the scene's historic cut-off (1960)
    historic_oversample: float = 1.0  # kept part rendered at this many times the stored size (>1: anti-aliasing)
    texture_scale: float = 1.0  # multiplies every material's texture density
    jpeg_quality: int = 92  # issue: JPEG quality ~92
    sees_landmark_min_fraction: float = 0.002  # sees_landmark = landmark_fraction >= this (0.2 % of the image)
    contemporary_process: ContemporaryProcess = field(default_factory=ContemporaryProcess)
    historic_process: HistoricProcess = field(default_factory=HistoricProcess)


PRESETS: dict[str, DemoPreset] = {
    "default": DemoPreset(),
    # for tests: renders in a few seconds; small images, coarser textures
    "tiny": DemoPreset(
        n_contemporary=24,
        n_historic=8,
        contemporary_size=(320, 240),
        historic_long_side=(480, 640),  # large enough that most tiny historic views register (tests need a test split)
        historic_kinds=(("square", 0.75), ("elevated", 0.25)),
        texture_scale=0.6,
        ring_radius_m=(18.0, 32.0),
        ring_arc_deg=(200.0, 340.0),  # the south front only: 20 views ~7 degrees apart, enough overlap for SfM
        historic_arc_deg=(210.0, 330.0),  # historic views of the same front, so the tests have a test split
        street_fraction=0.0,
        distractor_fraction=0.17,
        distractor_chain=0,  # isolated distractors: the tests' reference figures (FEATURES.md) are on these
        historic_process=HistoricProcess(contrast=(0.55, 0.85)),  # milder fading, so most tiny views register
    ),
}


def get_preset(name: str) -> DemoPreset:
    if name not in PRESETS:
        raise HistsceneError(f"unknown demo preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[name]


@dataclass
class Shot:
    """One planned camera: its pose (cam_from_world, ENU, OpenCV axes) and how it is rendered."""

    image_id: str
    role: str
    kind: str
    pose: Pose
    k_render: np.ndarray  # (3, 3) intrinsics of the render
    size_render: tuple[int, int]  # (width, height) px of the render
    long_side: int = 0  # historic: stored long side before the border
    crop_fractions: tuple[float, float, float, float] = (0, 0, 0, 0)


def _k(hfov_deg: float, width: int, height: int) -> np.ndarray:
    f = (width / 2) / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])


def _free(scene: DemoScene, epoch: str, xy: np.ndarray, margin: float = 0.7) -> bool:
    """Whether a camera can stand at ``xy`` (ENU m): open ground, not inside any object of ``epoch``."""
    key = ("footprints", epoch)
    if key not in scene._cache:
        scene._cache[key] = scene.footprints(epoch)
    fp = scene._cache[key]
    x, y = xy
    in_open = (abs(x) < SQUARE_HALF[0] - 1 and abs(y) < SQUARE_HALF[1] - 1) or (
        (abs(x) < STREET_HALF - 1 or abs(y) < STREET_HALF - 1) and max(abs(x), abs(y)) < STREET_END - 2
    )
    inside = (fp[:, 0] - margin < x) & (x < fp[:, 2] + margin) & (fp[:, 1] - margin < y) & (y < fp[:, 3] + margin)
    return in_open and not inside.any()


def _monument_target(rng: np.random.Generator) -> np.ndarray:
    (x0, y0, _), (x1, y1, _) = MONUMENT_BOUNDS
    return np.array([rng.uniform(0.6 * x0, 0.6 * x1), rng.uniform(0.3 * y0, 0.3 * y1), rng.uniform(4.0, 11.0)])


def _ring_position(rng, scene, epoch, radius, angle, height):
    for _ in range(100):
        r = rng.uniform(*radius)
        a = angle + rng.uniform(-0.05, 0.05)
        xy = np.array([r * np.cos(a), r * np.sin(a) * SQUARE_HALF[1] / SQUARE_HALF[0]])
        if _free(scene, epoch, xy):
            return np.array([*xy, rng.uniform(*height)])
        angle += rng.uniform(-0.1, 0.1)
    raise RuntimeError("demo: could not place a camera on the square (scene too crowded)")


def _street_position(rng, scene, epoch, street, dist, height, lateral=4.5):
    for _ in range(100):
        d, lat = rng.uniform(*dist), rng.uniform(-lateral, lateral)
        xy = np.array([(lat, d), (lat, -d), (d, lat), (-d, lat)][street])
        if _free(scene, epoch, xy):
            return np.array([*xy, rng.uniform(*height)])
    raise RuntimeError("demo: could not place a camera in a street (scene too crowded)")


def _landmark_fraction(scene, pose, k, w, h, epoch) -> float:
    return float(render_view(scene, pose, k, w, h, epoch=epoch, with_rgb=False)["landmark_mask"].mean())


def _lone_distractor(rng, scene: DemoScene, preset: DemoPreset, k: np.ndarray) -> Pose:
    """An isolated view facing away from the monument (``distractor_chain = 0``; nothing else overlaps it)."""
    w, h = preset.contemporary_size
    ep = "contemporary"
    for _ in range(200):
        if rng.random() < 0.5:
            c = _ring_position(rng, scene, ep, (12.0, 38.0), rng.uniform(0, 2 * np.pi), preset.camera_height_m)
        else:
            c = _street_position(rng, scene, ep, int(rng.integers(4)), (40.0, 90.0), preset.camera_height_m)
        away = np.arctan2(c[1], c[0]) + rng.uniform(-1.2, 1.2)  # facing away from the monument
        target = c + np.array([np.cos(away), np.sin(away), rng.uniform(-0.15, 0.1)])
        pose = look_at_cam_from_world(c, target)
        if _landmark_fraction(scene, pose, k, w, h, ep) == 0.0:
            return pose
    raise RuntimeError("demo: could not find a distractor view without the monument")


def _distractor_chain(rng, scene: DemoScene, preset: DemoPreset, members: int) -> list[tuple]:
    """A walker turning away from the monument: (kind, pose, K, size) of one turn view and ``members`` distractors.

    The turn view sees the monument's edge; for each distractor the walker turns further away
    (``turn_offsets_deg``) and walks 1.5-3 m the way it now looks, so that consecutive views overlap and share
    triangulable facade points.
    """
    w, h = preset.contemporary_size
    ep = "contemporary"
    offsets = np.radians(preset.turn_offsets_deg)
    if members + 1 > len(offsets):
        raise HistsceneError(f"demo preset: distractor_chain {members} needs {members + 1} turn_offsets_deg")
    for _ in range(200):
        if rng.random() < 0.6:
            c0 = _ring_position(rng, scene, ep, (14.0, 34.0), rng.uniform(0, 2 * np.pi), preset.camera_height_m)
        else:
            c0 = _street_position(rng, scene, ep, int(rng.integers(4)), (40.0, 80.0), preset.camera_height_m)
        to_monument = np.arctan2(-c0[1], -c0[0])
        side = rng.choice([-1.0, 1.0])
        views, ok, c = [], True, c0
        for j in range(members + 1):
            heading = to_monument + side * (offsets[j] + np.radians(rng.uniform(-4, 4)))
            if j:  # turn, then walk 1.5-3 m the way one now looks
                c = c + rng.uniform(1.5, 3.0) * np.array([np.cos(heading), np.sin(heading), 0.0])
                if not _free(scene, ep, c[:2]):
                    ok = False
                    break
            k = _k(rng.uniform(*preset.contemporary_hfov_deg), w, h)
            tilt = rng.uniform(0.0, 0.12) if j == 0 else rng.uniform(-0.1, 0.1)
            pose = look_at_cam_from_world(c, c + np.array([np.cos(heading), np.sin(heading), tilt]))
            frac = _landmark_fraction(scene, pose, k, w, h, ep)
            if (j == 0 and frac < 0.02) or (j > 0 and frac > 0.0):
                ok = False
                break
            views.append(("turn" if j == 0 else "distractor", pose, k, (w, h)))
        if ok:
            return views
    raise RuntimeError("demo: could not place a turning walker whose later views do not see the monument")


def plan_shots(scene: DemoScene, preset: DemoPreset, seed: int, roles=("contemporary", "historic")) -> list[Shot]:
    """Every camera of the dataset: poses, render intrinsics and sizes (deterministic in ``seed``)."""
    shots: list[Shot] = []
    rng = np.random.default_rng([seed, 1])
    w, h = preset.contemporary_size
    n = preset.n_contemporary
    n_dis = int(round(preset.distractor_fraction * n))
    n_chains = int(np.ceil(n_dis / preset.distractor_chain)) if n_dis and preset.distractor_chain else 0
    n_street = int(round(preset.street_fraction * (n - n_dis - n_chains)))
    n_ring = n - n_dis - n_chains - n_street
    n_alone = 0 if n_chains else n_dis  # distractor_chain = 0: isolated distractor views
    kinds = ["square"] * n_ring + ["street"] * n_street + ["distractor"] * n_alone
    ep = "contemporary"
    for i, kind in enumerate(kinds):
        k = _k(rng.uniform(*preset.contemporary_hfov_deg), w, h)
        if kind == "square":
            a0, a1 = np.radians(preset.ring_arc_deg)
            c = _ring_position(
                rng,
                scene,
                ep,
                preset.ring_radius_m,
                a0 + (a1 - a0) * (i + rng.uniform()) / n_ring,
                preset.camera_height_m,
            )
            pose = look_at_cam_from_world(c, _monument_target(rng))
        elif kind == "street":
            c = _street_position(rng, scene, ep, i % 4, (40.0, 90.0), preset.camera_height_m)
            pose = look_at_cam_from_world(c, _monument_target(rng))
        else:
            pose = _lone_distractor(rng, scene, preset, k)
        shots.append(Shot(f"demo-c{i:03d}", "contemporary", kind, pose, k, (w, h)))
    left = n_dis
    for _ in range(n_chains):
        members = min(preset.distractor_chain, left)
        left -= members
        for view in _distractor_chain(rng, scene, preset, members):
            shots.append(Shot(f"demo-c{len(shots):03d}", "contemporary", *view))

    rng = np.random.default_rng([seed, 2])
    m = preset.n_historic
    names = [k for k, _ in preset.historic_kinds]
    weights = np.array([p for _, p in preset.historic_kinds], float)
    counts = np.floor(weights / weights.sum() * m).astype(int)
    counts[0] += m - counts.sum()
    kinds = [name for name, c in zip(names, counts, strict=True) for _ in range(c)]
    ep = "historic"
    for i, kind in enumerate(kinds):
        hfov = rng.uniform(*preset.historic_hfov_deg)
        if kind == "square":
            c = _ring_position(
                rng, scene, ep, (12.0, 38.0), rng.uniform(*np.radians(preset.historic_arc_deg)), (1.4, 1.8)
            )
            target = _monument_target(rng)
        elif kind == "elevated":
            c = _ring_position(
                rng, scene, ep, (26.0, 34.0), rng.uniform(*np.radians(preset.historic_arc_deg)), (5.0, 25.0)
            )
            target = np.array([rng.uniform(-3, 3), rng.uniform(-1, 1), rng.uniform(3.0, 10.0)])
        elif kind == "distant":
            c = _street_position(rng, scene, ep, int(rng.integers(2)), (55.0, 95.0), (1.5, 8.0), lateral=4.0)
            target = _monument_target(rng)
            hfov = rng.uniform(20.0, 35.0)  # long lenses from afar
        elif kind == "central":
            for _ in range(100):
                c = np.array([rng.uniform(-3, 3), rng.choice([-1, 1]) * rng.uniform(6.5, 10.0), rng.uniform(1.5, 2.5)])
                if _free(scene, ep, c[:2], margin=0.3):
                    break
            target = np.array([rng.uniform(-4, 4), 0.0, rng.uniform(6.0, 13.0)])
            hfov = rng.uniform(60.0, 75.0)
        else:
            raise HistsceneError(f"demo preset: unknown historic view kind {kind!r}")
        aspect = float(rng.choice([4 / 3, 3 / 2, 5 / 4, 1.0, 3 / 4, 2 / 3]))
        long_side = int(rng.integers(preset.historic_long_side[0], preset.historic_long_side[1] + 1))
        cf = tuple(float(rng.uniform(*preset.historic_process.crop_fraction)) for _ in range(4))
        keep_w, keep_h = 1 - cf[0] - cf[1], 1 - cf[2] - cf[3]
        # render so that the kept part is ``oversample`` times the stored size
        if aspect >= 1:
            wc = long_side * preset.historic_oversample
            hc = wc / aspect
        else:
            hc = long_side * preset.historic_oversample
            wc = hc * aspect
        w0, h0 = int(round(wc / keep_w)), int(round(hc / keep_h))
        k = _k(hfov * (1 if aspect >= 1 else aspect), w0, h0)
        pose = look_at_cam_from_world(c, target)
        shots.append(Shot(f"demo-h{i:03d}", "historic", kind, pose, k, (w0, h0), long_side, cf))
    return [s for s in shots if s.role in roles]


def _make_contemporary(scene, shot, preset, seed):
    w, h = shot.size_render
    out = render_view(scene, shot.pose, shot.k_render, w, h, epoch="contemporary", texture_scale=preset.texture_scale)
    rng = np.random.default_rng([seed, 3, int(shot.image_id[-3:])])
    rgb = contemporary_look(out["rgb"], rng, preset.contemporary_process)
    return rgb, shot.k_render.copy(), out["landmark_mask"]


def _make_historic(scene, shot, preset, seed, strength: float = 1.0):
    w0, h0 = shot.size_render
    out = render_view(scene, shot.pose, shot.k_render, w0, h0, epoch="historic", texture_scale=preset.texture_scale)
    rng = np.random.default_rng([seed, 4, int(shot.image_id[-3:])])
    p = preset.historic_process
    cf = shot.crop_fractions
    x0, x1 = int(round(cf[0] * w0)), w0 - int(round(cf[1] * w0))
    y0, y1 = int(round(cf[2] * h0)), h0 - int(round(cf[3] * h0))
    wc, hc = x1 - x0, y1 - y0
    s = shot.long_side / max(wc, hc)
    w1, h1 = max(8, int(round(wc * s))), max(8, int(round(hc * s)))
    rgb = out["rgb"][y0:y1, x0:x1].astype(np.float32) / 255.0
    grey = rgb @ np.array([0.299, 0.587, 0.114], np.float32)  # orthochromatic-ish luminance
    grey = cv2.resize(grey, (w1, h1), interpolation=cv2.INTER_AREA)
    img = historic_look(grey, rng, p, strength=strength)
    img, left, top = paper_border(img, rng, p)
    # intrinsics of the stored image: crop shifts the principal point, resize scales (corner convention), border
    sx, sy = w1 / wc, h1 / hc
    k0 = shot.k_render
    k = np.array(
        [[k0[0, 0] * sx, 0, (k0[0, 2] - x0) * sx + left], [0, k0[1, 1] * sy, (k0[1, 2] - y0) * sy + top], [0, 0, 1.0]]
    )
    mask = cv2.resize(out["landmark_mask"][y0:y1, x0:x1].astype(np.uint8), (w1, h1), interpolation=cv2.INTER_NEAREST)
    full = np.zeros(img.shape[:2], bool)
    full[top : top + h1, left : left + w1] = mask > 0
    return img, k, full


_MAKERS = {"contemporary": _make_contemporary, "historic": _make_historic}


def make_image(scene: DemoScene, shot: Shot, preset: DemoPreset, seed: int, *, strength: float = 1.0):
    """Render and process one shot: (image uint8 (H, W, 3) RGB, K (3, 3) of the stored image, landmark mask (H, W)).

    ``strength``: of a historic shot's photographic defects (histscene.demo.photo.historic_look; 1: as generated)."""
    if shot.role == "historic":
        return _make_historic(scene, shot, preset, seed, strength)
    return _MAKERS[shot.role](scene, shot, preset, seed)


def encode_shot(
    scene: DemoScene, shot: Shot, preset: DemoPreset, seed: int, *, strength: float = 1.0
) -> tuple[bytes, np.ndarray, float, tuple]:
    """(JPEG bytes, K of the stored image, landmark fraction, (height, width)) of one shot (strength: make_image)."""
    img, k, mask = make_image(scene, shot, preset, seed, strength=strength)
    ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, preset.jpeg_quality])
    if not ok:
        raise RuntimeError(f"demo: JPEG encoding of {shot.image_id} failed")
    return buf.tobytes(), k, float(mask.mean()), img.shape[:2]


_WORKER_SCENE: dict[int, DemoScene] = {}  # per worker process: the scene of its seed, built once


def _encoded_in_worker(shot: Shot, preset: DemoPreset, seed: int):
    if seed not in _WORKER_SCENE:
        _WORKER_SCENE[seed] = build_scene(seed)
    return encode_shot(_WORKER_SCENE[seed], shot, preset, seed)


def render_shots(scene: DemoScene, shots: list[Shot], preset: DemoPreset, seed: int, *, workers: int = 1):
    """``encode_shot`` of every shot, in order, in ``workers`` processes (each builds the scene from the seed).

    Every shot draws from its own seeded generator, so the bytes do not depend on the worker count.
    """
    if workers <= 1 or len(shots) < 2:
        yield from (encode_shot(scene, shot, preset, seed) for shot in shots)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    ctx = multiprocessing.get_context("spawn")  # the caller may hold OpenMP / pycolmap threads
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        n = len(shots)
        yield from pool.map(_encoded_in_worker, shots, [preset] * n, [seed] * n, chunksize=4)


def _date(rng: np.random.Generator, role: str, preset: DemoPreset) -> tuple[str, int]:
    if role == "contemporary":
        day = dt.date(2023, 4, 1) + dt.timedelta(days=int(rng.integers(0, 540)))
        return day.isoformat(), day.year
    year = int(rng.integers(preset.historic_years[0], preset.historic_years[1] + 1))
    if rng.random() < 0.5:
        return str(year), year
    day = dt.date(year, 1, 1) + dt.timedelta(days=int(rng.integers(0, 365)))
    return day.isoformat(), year


def generate(
    *,
    layout: SceneLayout,
    origin: tuple[float, float, float],
    preset_name: str = "default",
    seed: int = 0,
    roles: tuple[str, ...] = ("contemporary", "historic"),
    overwrite: bool = False,
) -> pd.DataFrame:
    """Render the demo images into ``layout.images_dir(role)`` and write the truth folder.

    Args:
        origin: (lat°, lon°, alt m) of the scene's ENU origin (WGS84), for the simulated GPS.

    Returns the manifest rows (docs/CONTRACTS.md#manifests) of every generated image, both roles.
    Images already present with the checksum recorded in a previous run of the same preset and seed are not
    rendered again unless ``overwrite``.
    """
    preset = get_preset(preset_name)
    scene = build_scene(seed)
    # JSON round trip so that a stored generator record compares equal (tuples become lists)
    generator = json.loads(json.dumps({"preset": preset_name, "seed": seed, "config": dataclasses.asdict(preset)}))
    previous: dict[str, dict] = {}
    if not overwrite and layout.truth_cameras.exists() and layout.truth_scene.exists():
        try:
            same = read_json(layout.truth_scene).get("generator") == generator
        except (ValueError, KeyError):
            same = False
        if same:
            previous = {r["image_id"]: r for r in pd.read_parquet(layout.truth_cameras).to_dict("records")}
    shots = plan_shots(scene, preset, seed, roles)
    truth_rows, manifest_rows = [], []
    gps_rng = np.random.default_rng([seed, 5])
    date_rng = np.random.default_rng([seed, 6])

    def path_of(shot: Shot) -> Path:
        return layout.images_dir(shot.role) / f"{shot.image_id}.jpg"

    def reusable(shot: Shot) -> bool:
        prev = previous.get(shot.image_id)
        return prev is not None and path_of(shot).exists() and sha256_file(path_of(shot)) == prev["sha256"]

    todo = [shot for shot in shots if not reusable(shot)]
    # the default demo renders ~140 images (~12 s on one core); the tiny one is not worth starting processes
    workers = min(os.cpu_count() or 1, 4) if len(todo) >= 40 else 1
    rendered = render_shots(scene, todo, preset, seed, workers=workers)
    fresh = {shot.image_id for shot in todo}
    for shot in tqdm(shots, desc="demo images", unit="img", disable=None):
        path = path_of(shot)
        gps_noise = gps_rng.normal(0, [preset.gps_sigma_h_m, preset.gps_sigma_h_m, preset.gps_sigma_v_m])
        focal_noise = gps_rng.normal(0, preset.focal_error)
        date, year = _date(date_rng, shot.role, preset)
        if shot.image_id not in fresh:
            row = previous[shot.image_id]
        else:
            data, k, frac, (height, width) = next(rendered)
            with atomic_path(path) as tmp:
                tmp.write_bytes(data)
                os.chmod(tmp, 0o644)  # temporary files are created private; images are for everyone
            q, tv = shot.pose.qvec_wxyz, shot.pose.translation
            row = dict(
                image_id=shot.image_id,
                role=shot.role,
                qw=q[0],
                qx=q[1],
                qy=q[2],
                qz=q[3],
                tx=tv[0],
                ty=tv[1],
                tz=tv[2],
                width=width,
                height=height,
                fx=k[0, 0],
                fy=k[1, 1],
                cx=k[0, 2],
                cy=k[1, 2],
                sees_landmark=frac >= preset.sees_landmark_min_fraction,
                landmark_fraction=frac,
                kind=shot.kind,
                sha256=hashlib.sha256(data).hexdigest(),
            )
        truth_rows.append(row)
        manifest = dict(
            image_id=shot.image_id,
            role=shot.role,
            source="demo",
            source_id=shot.image_id.removeprefix("demo-"),
            path=layout.rel(path),
            url=None,
            licence="CC0-1.0",
            licence_url="https://creativecommons.org/publicdomain/zero/1.0/",
            creator="histscene demo generator",
            attribution="Synthetic image by the histscene demo generator (CC0-1.0)",
            title=f"Synthetic landmark, {shot.role} view {shot.image_id}",
            date=date,
            year=year,
            lat=None,
            lon=None,
            alt=None,
            compass_deg=None,
            focal_px=None,
            width=int(row["width"]),
            height=int(row["height"]),
            sha256=row["sha256"],
            extra=f'{{"preset": "{preset_name}", "seed": {seed}}}',
        )
        if shot.role == "contemporary":
            lat, lon, alt = enu_to_geodetic(shot.pose.centre + gps_noise, origin)
            manifest.update(
                lat=float(lat), lon=float(lon), alt=float(alt), focal_px=float(row["fx"] * (1 + focal_noise))
            )
        manifest_rows.append(manifest)
    truth = pd.DataFrame(truth_rows, columns=TRUTH_COLUMNS)
    truth["sees_landmark"] = truth["sees_landmark"].astype(bool)
    write_json(layout.truth_scene, {**scene.to_dict(), "generator": generator})
    write_parquet(layout.truth_cameras, truth)
    return pd.DataFrame(manifest_rows)
