"""The demo landmark: determinism, exact truth, intrinsics after crops, epochs, the source's manifest rows."""

from __future__ import annotations

import dataclasses
import hashlib

import cv2
import numpy as np
import pandas as pd
import pytest

from histscene.config import get_scene_config
from histscene.demo import build_scene, load_scene, point_surface_distance, render_view, surface_normal_at
from histscene.demo.generate import TRUTH_COLUMNS, get_preset, make_image, plan_shots
from histscene.demo.photo import HistoricProcess
from histscene.geometry import Pose, look_at_cam_from_world
from histscene.layout import SceneLayout
from histscene.sources import get_source

MANIFEST_COLUMNS = [
    "image_id", "role", "source", "source_id", "path", "url", "licence", "licence_url", "creator", "attribution",
    "title", "date", "year", "lat", "lon", "alt", "compass_deg", "focal_px", "width", "height", "sha256", "extra",
]  # fmt: skip


def _ingest(root, overwrite=False, **options):
    cfg = get_scene_config("demo-tiny")
    src = cfg.sources[0]
    src = dataclasses.replace(src, options={**src.options, **options})
    layout = SceneLayout.of(cfg.name, root)
    rows = get_source("demo").ingest(scene=cfg, source=src, layout=layout, overwrite=overwrite)
    return layout, rows


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    layout, rows = _ingest(tmp_path_factory.mktemp("demo"))
    truth = pd.read_parquet(layout.truth_cameras)
    return layout, rows, truth, load_scene(layout.truth_scene)


def _k(row) -> np.ndarray:
    return np.array([[row.fx, 0, row.cx], [0, row.fy, row.cy], [0, 0, 1.0]])


def _pose(row) -> Pose:
    return Pose.from_qt([row.qw, row.qx, row.qy, row.qz], [row.tx, row.ty, row.tz])


def _grey(path) -> np.ndarray:
    return cv2.imread(str(path), cv2.IMREAD_GRAYSCALE).astype(np.float32)


def _ncc(a, b) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def test_manifest_rows_follow_the_contract(tiny):
    layout, rows, truth, _ = tiny
    assert list(rows.columns) == MANIFEST_COLUMNS
    preset = get_preset("tiny")
    con, his = rows[rows.role == "contemporary"], rows[rows.role == "historic"]
    assert len(con) == preset.n_contemporary and len(his) == preset.n_historic
    assert con.image_id.str.fullmatch(r"demo-c\d{3}").all() and his.image_id.str.fullmatch(r"demo-h\d{3}").all()
    assert con[["lat", "lon", "alt", "focal_px"]].notna().all().all()
    assert his[["lat", "lon", "alt", "focal_px"]].isna().all().all()
    assert (his.year < 1960).all() and (con.year > 2000).all()
    assert (rows.licence == "CC0-1.0").all() and (rows.source == "demo").all()
    for r in rows.itertuples():
        path = layout.abs(r.path)
        assert r.path == f"images/{r.role}/{r.image_id}.jpg"
        assert hashlib.sha256(path.read_bytes()).hexdigest() == r.sha256
        h, w = cv2.imread(str(path)).shape[:2]
        assert (w, h) == (r.width, r.height)
    assert list(truth.columns) == TRUTH_COLUMNS
    assert set(truth.image_id) == set(rows.image_id)


def test_gps_is_noisy_but_near_the_true_centre(tiny):
    layout, rows, truth, _ = tiny
    from histscene.geometry import geodetic_to_enu

    cfg = get_scene_config("demo-tiny")
    origin = (cfg.origin.lat, cfg.origin.lon, cfg.origin.alt)
    con = rows[rows.role == "contemporary"].set_index("image_id")
    t = truth.set_index("image_id").loc[con.index]
    centres = np.stack([_pose(r).centre for r in t.itertuples()])
    enu = geodetic_to_enu(con.lat.to_numpy(), con.lon.to_numpy(), con.alt.to_numpy(), origin)
    err = np.linalg.norm((enu - centres)[:, :2], axis=1)
    assert 0.5 < np.median(err) < 8.0  # sigma 2.5 m per axis: median radial error ~2.9 m
    rel = con.focal_px.to_numpy() / t.fx.to_numpy() - 1
    assert 0 < np.abs(rel).max() < 0.15


def test_same_seed_gives_identical_bytes_and_resume_skips(tiny, tmp_path):
    layout, rows, truth, _ = tiny
    layout2, rows2 = _ingest(tmp_path)
    assert rows2.sha256.tolist() == rows.sha256.tolist()
    pd.testing.assert_frame_equal(pd.read_parquet(layout2.truth_cameras), truth)
    assert layout2.truth_scene.read_text() == layout.truth_scene.read_text()
    # a rerun reuses complete files (same mtime) and rewrites a damaged one
    victim = layout2.abs(rows2.path.iloc[0])
    victim.write_bytes(b"damaged")
    other = layout2.abs(rows2.path.iloc[1])
    mtime = other.stat().st_mtime_ns
    _, rows3 = _ingest(tmp_path)
    assert other.stat().st_mtime_ns == mtime
    assert hashlib.sha256(victim.read_bytes()).hexdigest() == rows.sha256.iloc[0]
    assert rows3.sha256.tolist() == rows.sha256.tolist()


def test_other_seed_gives_other_images(tiny, tmp_path):
    _, rows, _, _ = tiny
    _, rows2 = _ingest(tmp_path, seed=1)
    assert not set(rows2.sha256) & set(rows.sha256)


def test_unknown_option_is_named(tmp_path):
    with pytest.raises(ValueError, match="bogus"):
        _ingest(tmp_path, bogus=1)
    with pytest.raises(ValueError, match="huge"):
        _ingest(tmp_path, preset="huge")


def test_depth_is_the_analytic_plane_distance(tiny):
    _, _, truth, scene = tiny
    row = next(truth[truth.role == "contemporary"].itertuples())
    out = render_view(scene, _pose(row), _k(row), int(row.width), int(row.height))
    rng = np.random.default_rng(0)
    ys, xs = np.nonzero(out["face_id"] >= 0)
    pick = rng.choice(len(ys), 200, replace=False)
    pose, k_inv = _pose(row), np.linalg.inv(_k(row))
    for y, x in zip(ys[pick], xs[pick], strict=True):
        f = scene.faces[out["face_id"][y, x]]
        ray_cam = k_inv @ [x + 0.5, y + 0.5, 1.0]  # z = 1
        ray_world = pose.rotation.T @ ray_cam
        s = (f.origin - pose.centre) @ f.normal / (ray_world @ f.normal)  # world hit = centre + s * ray
        assert out["depth"][y, x] == pytest.approx(s, rel=1e-4)
        hit = pose.centre + s * ray_world
        a = (hit - f.origin) @ f.u / (f.u @ f.u)
        b = (hit - f.origin) @ f.v / (f.v @ f.v)
        assert -1e-3 <= a <= 1 + 1e-3 and -1e-3 <= b <= 1 + 1e-3  # the hit lies on that face
    assert np.isinf(out["depth"][out["face_id"] < 0]).all()


def test_projected_monument_points_land_on_the_landmark_at_their_depth(tiny):
    _, _, truth, scene = tiny
    # points on the south face of the entablature (y = -3.5, x in [-12.5, 12.5], z in [12, 14.5])
    xs, zs = np.meshgrid(np.linspace(-12, 12, 13), np.linspace(12.3, 14.2, 4))
    pts = np.stack([xs.ravel(), np.full(xs.size, -3.5), zs.ravel()], 1)
    checked = 0
    for row in truth[(truth.role == "contemporary") & truth.sees_landmark].itertuples():
        pose, k = _pose(row), _k(row)
        cam = pose.transform(pts)
        if (cam[:, 2] <= 0).any():
            continue
        uv = cam @ k.T
        uv = uv[:, :2] / uv[:, 2:]
        inside = (uv[:, 0] >= 1) & (uv[:, 0] < row.width - 1) & (uv[:, 1] >= 1) & (uv[:, 1] < row.height - 1)
        to_cam = pose.centre - pts
        facing = -to_cam[:, 1] / np.linalg.norm(to_cam, axis=1)  # cosine to the face normal (0, -1, 0)
        inside &= facing > 0.3  # at grazing angles a point 0.5 m from the edge is within a pixel of it
        if inside.sum() < 10:
            continue
        out = render_view(scene, pose, k, int(row.width), int(row.height), with_rgb=False)
        ix, iy = uv[inside, 0].astype(int), uv[inside, 1].astype(int)
        on = out["landmark_mask"][iy, ix]
        # the plane y = -3.5 seen through each pixel's centre: camera z of the hit, computed independently
        rays = (np.stack([ix + 0.5, iy + 0.5, np.ones_like(ix, float)], 1) @ np.linalg.inv(k).T) @ pose.rotation
        s = (-3.5 - pose.centre[1]) / rays[:, 1]  # world hit = centre + s * ray, and camera z = s (ray z_cam = 1)
        depth = out["depth"][iy, ix]
        bad = depth > s * (1 + 1e-4)
        assert not bad.any(), (row.image_id, pts[inside][bad])  # nothing behind the face shows through it
        # the face itself, unless a nearer object (a statue, a lamp post) stands in front of it
        assert (np.abs(depth - s) < 1e-4 * s).mean() > 0.9 or (depth < 0.9 * s).any()
        if (np.abs(depth - s) < 1e-4 * s).all():
            assert on.all()
            checked += 1
    assert checked >= 5


def _shift_px(stored: np.ndarray, ref: np.ndarray) -> float:
    """Translation (px) between two grey images by phase correlation, after a blur that evens out filtering."""
    a = cv2.GaussianBlur(stored, (0, 0), 1.5)
    b = cv2.GaussianBlur(ref, (0, 0), 1.5)
    win = cv2.createHanningWindow(a.shape[::-1], cv2.CV_32F)
    (dx, dy), _ = cv2.phaseCorrelate(a.astype(np.float32), b.astype(np.float32), win)
    return float(np.hypot(dx, dy))


def test_stored_images_are_the_render_at_the_truth_intrinsics(tiny):
    layout, rows, truth, scene = tiny
    paths = rows.set_index("image_id").path
    for role in ("contemporary", "historic"):
        for row in truth[(truth.role == role) & truth.sees_landmark].head(3).itertuples():
            stored = _grey(layout.abs(paths[row.image_id]))
            out = render_view(scene, _pose(row), _k(row), int(row.width), int(row.height), epoch=role)
            ref = cv2.cvtColor(out["rgb"], cv2.COLOR_RGB2GRAY).astype(np.float32)
            m = int(0.08 * max(stored.shape))  # the historic paper border is not part of the render
            inner = (slice(m, -m), slice(m, -m))
            assert _shift_px(stored[inner], ref[inner]) < 0.75, row.image_id
            shifted = _k(row)
            shifted[0, 2] += 3.0
            off = render_view(scene, _pose(row), shifted, int(row.width), int(row.height), epoch=role)["rgb"]
            off = cv2.cvtColor(off, cv2.COLOR_RGB2GRAY).astype(np.float32)
            assert _shift_px(stored[inner], off[inner]) > 2.0  # the check can tell a 3 px error
            if role == "contemporary":
                assert out["landmark_mask"].mean() == pytest.approx(row.landmark_fraction, abs=1e-9)
            else:  # the paper border counts as 'not monument' in the truth
                assert row.landmark_fraction <= out["landmark_mask"].mean() + 0.01


def test_crop_resize_and_border_update_the_intrinsics_exactly():
    scene = build_scene(0)
    preset = get_preset("tiny")
    clean = HistoricProcess(
        sepia_probability=0.0, blur_sigma_px=(0, 0), contrast=(1, 1), gamma=(1, 1), black_level=(0, 0),
        grain_sigma=(0, 0), vignetting=(0, 0), dust=(0, 0), scratches=(0, 0), border_fraction=(0.04, 0.04),
        crop_fraction=(0.1, 0.1),
    )  # fmt: skip
    # downsampled historic views (as in the default preset), so resampling blur does not bias the phase check
    preset = dataclasses.replace(preset, historic_process=clean, historic_long_side=(240, 400))
    shots = [s for s in plan_shots(scene, preset, 0, roles=("historic",)) if s.kind in ("square", "elevated")]
    for shot in shots[:3]:
        img, k, mask = make_image(scene, shot, preset, 0)
        h, w = img.shape[:2]
        # crop 10 % per side, resize to the stored long side, then a 4 % paper border on every side
        border = round(0.04 * (max(h, w) / 1.08))
        assert k[0, 2] == pytest.approx(w / 2, abs=1.0) and k[1, 2] == pytest.approx(h / 2, abs=1.0)
        assert k[0, 0] == pytest.approx(shot.k_render[0, 0] * (w - 2 * border) / (0.8 * shot.size_render[0]), rel=0.02)
        out = render_view(scene, shot.pose, k, w, h, epoch="historic")
        ref = cv2.cvtColor(out["rgb"], cv2.COLOR_RGB2GRAY).astype(np.float32)
        got = img[..., 0].astype(np.float32)
        b = border + 2
        inner = (slice(b, h - b), slice(b, w - b))
        assert _shift_px(got[inner], ref[inner]) < 0.3
        assert (mask[inner] == out["landmark_mask"][inner]).mean() > 0.98
        assert not mask[:border].any() and not mask[:, :border].any()  # the paper is not the monument


def test_historic_strength_scales_the_defects_and_keeps_the_geometry():
    scene = build_scene(0)
    preset = get_preset("tiny")
    shot = next(s for s in plan_shots(scene, preset, 0) if s.role == "historic" and s.kind == "square")
    full, k, _ = make_image(scene, shot, preset, 0)
    assert np.array_equal(make_image(scene, shot, preset, 0, strength=1.0)[0], full)  # the default, bit for bit
    h, w = full.shape[:2]
    ref = cv2.cvtColor(render_view(scene, shot.pose, k, w, h, epoch="historic")["rgb"], cv2.COLOR_RGB2GRAY)
    b = int(0.08 * max(h, w))  # inside the paper border
    inner = (slice(b, h - b), slice(b, w - b))
    ncc = {}
    for strength in (0.0, 0.5, 1.0):
        img, k_s, _ = make_image(scene, shot, preset, 0, strength=strength)
        assert img.shape == full.shape and np.array_equal(k_s, k)  # same crop, border and intrinsics
        ncc[strength] = _ncc(img[inner][..., 1].astype(np.float32), ref[inner].astype(np.float32))
        if strength == 0.0:  # an ideal print: untoned grey
            assert np.array_equal(img[inner][..., 0], img[inner][..., 2])
    assert ncc[0.0] > ncc[0.5] > ncc[1.0], ncc
    assert ncc[0.0] > ncc[1.0] + 0.03, ncc  # 0.80 against 0.73 when written (resampling caps both)
    with pytest.raises(ValueError, match="strength must be in"):
        make_image(scene, shot, preset, 0, strength=1.5)


def test_distractors_do_not_see_the_landmark(tiny):
    _, _, truth, scene = tiny
    dis = truth[truth.kind == "distractor"]
    assert 0.15 <= len(dis) / (truth.role == "contemporary").sum() <= 0.2
    assert not dis.sees_landmark.any() and (dis.landmark_fraction == 0).all()
    row = next(dis.itertuples())
    out = render_view(scene, _pose(row), _k(row), int(row.width), int(row.height), with_rgb=False)
    assert not out["landmark_mask"].any()
    assert truth[truth.kind != "distractor"].sees_landmark.all()


def test_epochs_have_their_own_objects():
    scene = build_scene(0)
    groups = {e: {scene.primitives[scene.faces[i].prim].id.rsplit("-", 1)[0] for i in scene.face_indices(e)}
              for e in ("contemporary", "historic")}  # fmt: skip
    assert {"kiosk", "fountain", "tram"} <= groups["historic"] - groups["contemporary"]
    assert {"car", "shelter", "sign"} <= groups["contemporary"] - groups["historic"]
    # looking at the fountain (historic only) from the south: the historic render stops at it
    pose = look_at_cam_from_world(np.array([0.0, -32.0, 1.7]), np.array([0.0, -22.0, 2.0]))
    k = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    old = render_view(scene, pose, k, 160, 120, epoch="historic", with_rgb=False)["depth"][60, 80]
    new = render_view(scene, pose, k, 160, 120, epoch="contemporary", with_rgb=False)["depth"][60, 80]
    assert 8.0 < old < 11.0  # the fountain's column at y = -22.6, ~9.4 m away
    assert new > 20.0  # nothing there now: the gate behind it


def test_surface_distance_and_normals():
    scene = build_scene(0)
    pts = np.array([[0.0, -4.3, 0.6], [0.0, 0.0, 21.9], [-13.7, 0.0, 0.9]])  # plinth south, top, plinth west
    d = point_surface_distance(scene, pts)
    np.testing.assert_allclose(d, [0.3, 0.4, 0.7], atol=1e-9)
    np.testing.assert_allclose(surface_normal_at(scene, pts), [[0, -1, 0], [0, 0, 1], [-1, 0, 0]], atol=1e-12)


def test_points_near_an_edge_are_told_from_points_on_a_face():
    from histscene.demo.scene import near_an_edge

    scene = build_scene(0)
    # on the plinth's south face (0.3 m and 0.05 m in front of it), and 5 cm from its south-west vertical edge
    pts = np.array([[0.0, -4.3, 0.6], [0.0, -4.05, 0.6], [-13.05, -4.05, 0.6]])
    assert near_an_edge(scene, pts, margin_m=0.15).tolist() == [False, False, True]
    assert near_an_edge(scene, pts[:2], margin_m=1.0).all()  # the ground and the plinth top within 1 m more


def test_scene_json_round_trip(tiny):
    _, _, _, loaded = tiny
    fresh = build_scene(0)
    assert len(loaded.faces) == len(fresh.faces)
    for a, b in zip(loaded.faces, fresh.faces, strict=True):
        assert a.material == b.material and a.seed == b.seed and a.present_in == b.present_in
        np.testing.assert_allclose(a.origin, b.origin, atol=1e-6)
        np.testing.assert_allclose(a.normal, b.normal, atol=1e-6)


def test_distractor_chains_turn_away_step_by_step():
    """Default-style distractors: a walker's turn view sees the monument's edge, the next steps do not, and
    consecutive views stand 1.5-3 m apart and turn further away (so they overlap and SfM can place them)."""
    scene = build_scene(0)
    preset = dataclasses.replace(
        get_preset("tiny"), n_contemporary=20, distractor_fraction=0.2, distractor_chain=2, ring_arc_deg=(0, 360)
    )
    shots = plan_shots(scene, preset, 0, roles=("contemporary",))
    kinds = [s.kind for s in shots]
    assert kinds.count("distractor") == 4 and kinds.count("turn") == 2 and len(shots) == 20
    w, h = preset.contemporary_size
    for start in [i for i, k in enumerate(kinds) if k == "turn"]:
        chain = shots[start : start + 3]
        assert [s.kind for s in chain] == ["turn", "distractor", "distractor"]
        fractions = [
            render_view(scene, s.pose, s.k_render, w, h, with_rgb=False)["landmark_mask"].mean() for s in chain
        ]
        assert fractions[0] >= 0.02 and fractions[1] == 0 and fractions[2] == 0
        centres = np.stack([s.pose.centre for s in chain])
        steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
        assert (steps > 1.4).all() and (steps < 3.1).all()
        # the angle between the optical axis (horizontal part) and the direction to the monument grows
        away = []
        for s in chain:
            axis, to_monument = s.pose.optical_axis[:2], -s.pose.centre[:2]
            cos = axis @ to_monument / np.linalg.norm(axis) / np.linalg.norm(to_monument)
            away.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
        assert away[0] < away[1] < away[2] and away[0] > 25


def test_images_rendered_in_worker_processes_are_byte_identical():
    from histscene.demo.generate import render_shots

    scene = build_scene(0)
    preset = get_preset("tiny")
    shots = plan_shots(scene, preset, 0, roles=("contemporary", "historic"))
    pick = shots[:2] + shots[-2:]  # both roles
    serial = list(render_shots(scene, pick, preset, 0, workers=1))
    parallel = list(render_shots(scene, pick, preset, 0, workers=2))
    assert [s[0] for s in serial] == [p[0] for p in parallel]  # JPEG bytes, in order
    assert all(np.array_equal(s[1], p[1]) and s[2:] == p[2:] for s, p in zip(serial, parallel, strict=True))
