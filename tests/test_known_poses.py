"""Known-pose reconstruction: rendered panoramas with noisy GPS and headings, through the real reconstruct stage."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pycolmap
import pytest
from PIL import Image

from histscene.build import align, ingest, reconstruct
from histscene.build.epipolar_rematch import epipolar_matches
from histscene.build.known_poses import can_use_known_poses, rotation_at_centre
from histscene.build.rigs import cam_from_enu_heading
from histscene.build.run import local_scene_config
from histscene.config import KnownPosesConfig, ReconstructConfig
from histscene.demo import build_scene, render_view
from histscene.geometry import Pose, enu_to_geodetic, geodetic_to_enu, umeyama
from histscene.layout import SceneLayout, read_json

ORIGIN = (46.52, 6.63, 0.0)  # arbitrary WGS84 origin of the synthetic ENU frame
# panorama centres on the demo square (ENU metres, camera height 1.6 m), 5 headings each
CENTRES = np.array([[-18.0, -14.0], [0.0, -20.0], [18.0, -14.0], [-12.0, 8.0], [12.0, 8.0]])
HEADINGS = [0.0, 30.0, 330.0, 60.0, 300.0]  # all look roughly north, at the gate and the buildings beyond
W, H, F = 320, 240, 160.0  # px: 90° horizontal field of view


@pytest.fixture(scope="module")
def panorama_scene(tmp_path_factory):
    """A local-source scene of 25 rendered frames (5 panoramas); GPS off by up to ~1.5 m, headings by ~1°."""
    root = tmp_path_factory.mktemp("kp")
    rng = np.random.default_rng(3)
    world = build_scene(0)
    k = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
    (root / "c").mkdir()
    (root / "h").mkdir()
    rows, truth = [], {}
    for p, xy in enumerate(CENTRES):
        centre = np.array([xy[0], xy[1], 1.6])
        gps = centre + np.r_[rng.normal(0, 1.0, 2), 0.0]
        lat, lon, _ = enu_to_geodetic(gps, ORIGIN)
        yaw_error = rng.normal(0, 1.0)
        for j, heading in enumerate(HEADINGS):
            name = f"p{p}_{j}.png"
            pose = Pose.from_centre(cam_from_enu_heading(heading), centre)
            rgb = render_view(world, pose, k, W, H)["rgb"]
            Image.fromarray(rgb).save(root / "c" / name)
            recorded = "285:315" if (p, j) == (4, 4) else f"{(heading + yaw_error) % 360:.2f}"  # p4_4: 300
            rows.append({"image": name, "lat": lat, "lon": lon, "heading_deg": recorded, "pano_id": f"P{p}"})
            truth[name] = centre
    Image.fromarray(rgb).save(root / "h" / "old.png")
    pd.DataFrame(rows).to_csv(root / "gps.csv", index=False)
    cfg = local_scene_config("pano", contemporary=root / "c", historic=root / "h", gps=root / "gps.csv")
    layout = SceneLayout(root / "scene" / "pano")
    ingest.run(scene=cfg, layout=layout)
    return cfg, layout, truth


def test_auto_picks_known_poses_only_with_headings_and_panoramas(panorama_scene):
    _, layout, _ = panorama_scene
    manifest = pd.read_parquet(layout.manifest("contemporary"))
    assert can_use_known_poses(manifest)
    assert not can_use_known_poses(manifest.assign(compass_deg=np.nan))  # the demo: no headings
    assert not can_use_known_poses(manifest.assign(extra=None))  # no panorama ids


def test_known_poses_put_the_frames_in_one_metric_model(panorama_scene):
    cfg, layout, truth = panorama_scene
    summary = reconstruct.run(scene=cfg, layout=layout)
    assert summary["mapper"] == "known_poses"
    assert summary["models"] == 1
    assert summary["registered"] >= 20  # of 25 (24 with a heading)
    assert summary["mean_reprojection_error_px"] < 1.5
    model = pycolmap.Reconstruction(str(layout.model_dir))
    manifest = pd.read_parquet(layout.manifest("contemporary")).set_index("path")
    origin = (cfg.origin.lat, cfg.origin.lon, cfg.origin.alt)
    names, got, want, gps = [], [], [], []
    for image in model.images.values():
        if image.has_pose:
            name = image.name.split("local-")[-1]
            names.append(name)
            got.append(image.projection_center())
            want.append(truth[name])
            row = manifest.loc[image.name]
            gps.append(np.asarray(geodetic_to_enu(row["lat"], row["lon"], 0.0, origin), float).reshape(3))
    got, want, gps = np.array(got), np.array(want), np.array(gps)
    # frames of one panorama (its rig) keep one centre; p4_4 (heading range only) joins the p4 rig at the
    # rotation its homographies with its siblings give (rotations_from_homographies, the default)
    for p in range(len(CENTRES)):
        members = [g for n, g in zip(names, got, strict=True) if n.startswith(f"p{p}_")]
        if len(members) > 1:
            assert np.ptp(np.array(members), axis=0).max() < 0.3
    heading = summary["heading_check"]  # headings were recorded ~1° off: the model keeps them
    assert heading["frames"] >= 20 and not heading["flagged"] and heading["p90_deg"] < 3.0
    averaged = summary["rigs"]["rotations_from_homographies"]
    assert averaged["frames"] == 25 and averaged["frames_without_recorded_heading"] == 1
    assert abs(averaged["elevation_deg"]["median"]) < 1.0  # the frames were rendered level
    by_name = {im.name.split("local-")[-1]: im for im in model.images.values() if im.has_pose}
    assert "p4_4.png" in by_name and "p4_0.png" in by_name
    rel = (
        by_name["p4_4.png"].cam_from_world().rotation.matrix()
        @ by_name["p4_0.png"].cam_from_world().rotation.matrix().T
    )
    true_rel = cam_from_enu_heading(HEADINGS[4]) @ cam_from_enu_heading(HEADINGS[0]).T
    assert np.degrees(np.arccos(np.clip((np.trace(rel @ true_rel.T) - 1) / 2, -1, 1))) < 1.0
    # the GPS position priors fix the gauge: the model sits on the GPS in the scene's ENU frame without any
    # similarity (horizontal offsets ~ the 1 m GPS noise), and its scale is the GPS's own (the least-squares
    # similarity of the true layout onto the noisy GPS), not a drift of the bundle adjustment
    horizontal = np.linalg.norm((got - gps)[:, :2], axis=1)
    assert np.median(horizontal) < 2.0  # measured 1.2-1.5 m between runs (multi-threaded BA)
    gps_scale = umeyama(gps, want, with_scale=True).scale
    sim = umeyama(got, want, with_scale=True)
    assert abs(sim.scale - gps_scale) < 0.03  # without priors: 0.93-1.19 over three runs (REGISTRATION.md)
    assert np.median(np.linalg.norm(sim.apply(got) - want, axis=1)) < 0.5  # shape: 0.1 m with priors
    # ... and the align stage finds it metric
    align.run(scene=cfg, layout=layout)
    report = read_json(layout.alignment)
    assert report["metric"]
    assert report["residual_horizontal_m"]["median"] < 2.5


def test_heading_drift_flags_a_model_whose_frames_turned_from_their_recorded_headings():
    from types import SimpleNamespace

    from histscene.build.rigs import heading_drift

    def image(name, heading):
        rot = SimpleNamespace(matrix=lambda: cam_from_enu_heading(heading))
        return SimpleNamespace(name=name, has_pose=True, cam_from_world=lambda: SimpleNamespace(rotation=rot))

    recorded = [10.0, 100.0, 200.0, 350.0, np.nan]
    manifest = pd.DataFrame({"path": [f"f{i}" for i in range(5)], "compass_deg": recorded})
    faced = [12.0, 99.0, 201.0, 2.0, 0.0]  # 2° ... 12° across north; the last frame has no recorded heading
    model = SimpleNamespace(images={i: image(f"f{i}", h) for i, h in enumerate(faced)})
    check = heading_drift(model, manifest, max_p90_deg=15.0)
    assert check["frames"] == 4 and check["max_deg"] == pytest.approx(12.0) and not check["flagged"]
    turned = SimpleNamespace(images={i: image(f"f{i}", h + 37.0) for i, h in enumerate(recorded[:4])})
    check = heading_drift(turned, manifest, max_p90_deg=15.0)
    assert check["flagged"] and check["p90_deg"] == pytest.approx(37.0)
    assert heading_drift(model, manifest.assign(compass_deg=np.nan), max_p90_deg=15.0) is None


def test_guided_matching_keeps_only_epipolar_consistent_descriptor_matches():
    """Pose-derived F: a feature matches the best descriptor on its epipolar band, never one off the band."""
    rng = np.random.default_rng(0)
    k = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
    world = rng.uniform([-10, -5, 8], [10, 5, 30], (200, 3))  # points in front of camera 1 (its frame = world)
    r2 = cam_from_enu_heading(10.0) @ cam_from_enu_heading(0.0).T  # camera 2: 10° yaw, 2 m to the right
    t2 = -r2 @ np.array([2.0, 0.0, 0.0])
    x1 = world @ k.T
    x1 = x1[:, :2] / x1[:, 2:]
    c2 = world @ r2.T + t2
    x2 = c2 @ k.T
    x2 = x2[:, :2] / x2[:, 2:]
    desc = rng.normal(size=(200, 128)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    noisy = desc + 0.02 * rng.normal(size=desc.shape).astype(np.float32)
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    # image 2: the true projections, plus for the first 20 points a copy of the descriptor 40 px off the line
    decoy_xy = x2[:20] + np.array([0.0, 40.0])
    xy2 = np.r_[x2, decoy_xy].astype(np.float32)
    d2 = np.r_[noisy, desc[:20]]
    e = np.array([[0, -t2[2], t2[1]], [t2[2], 0, -t2[0]], [-t2[1], t2[0], 0]]) @ r2
    fmat = np.linalg.inv(k).T @ e @ np.linalg.inv(k)
    cfg = ReconstructConfig()
    matches = epipolar_matches(x1.astype(np.float32), desc, xy2, d2, fmat / np.linalg.norm(fmat), cfg)
    assert len(matches) >= 150  # of 200 (points whose epipolar bands cross keep a second candidate)
    assert np.all(matches[:, 0] == matches[:, 1])  # every match is the true one: no decoy (index >= 200)
    # a wrong pose (camera 2 yawed 20° more) puts the true correspondences off the band
    wrong = fmat @ (k @ cam_from_enu_heading(20.0) @ np.linalg.inv(k))
    assert len(epipolar_matches(x1.astype(np.float32), desc, xy2, d2, wrong / np.linalg.norm(wrong), cfg)) < 20


def test_rotation_at_a_known_centre_from_two_point_ransac():
    rng = np.random.default_rng(0)
    r_true = cam_from_enu_heading(37.0)
    dirs = rng.normal(size=(60, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    bearings = dirs @ r_true.T + rng.normal(0, 1e-3, (60, 3))  # ~0.06 deg of noise
    bearings[:25] = rng.normal(size=(25, 3))  # 25 of 60 correspondences wrong
    bearings /= np.linalg.norm(bearings, axis=1, keepdims=True)
    r, inliers = rotation_at_centre(bearings, dirs, max_angle_rad=np.radians(0.5), iterations=200, rng=rng)
    assert inliers[25:].all() and inliers[:25].sum() <= 2
    assert np.degrees(np.arccos(np.clip((np.trace(r @ r_true.T) - 1) / 2, -1, 1))) < 0.1
    assert np.isclose(np.linalg.det(r), 1.0)
    none, mask = rotation_at_centre(bearings[:1], dirs[:1], max_angle_rad=0.01, iterations=10, rng=rng)
    assert none is None and not mask.any()


def test_heading_ranges_are_read_from_the_gps_file_and_checked_with_wrap():
    from histscene.build.rigs import heading_in_range, heading_of, heading_ranges
    from histscene.sources.local import heading_range

    assert heading_range("225:270") == [225.0, 270.0] and heading_range("350:10") == [350.0, 10.0]
    assert heading_range("45") is None and heading_range("a:b") is None and heading_range(float("nan")) is None
    manifest = pd.DataFrame(
        {"path": ["a", "b"], "extra": ['{"pano_id": "P", "heading_range_deg": [350.0, 10.0]}', '{"pano_id": "P"}']}
    )
    assert heading_ranges(manifest) == {"a": (350.0, 10.0)}
    assert heading_in_range(355.0, (350.0, 10.0), 0.0) and heading_in_range(5.0, (350.0, 10.0), 0.0)
    assert not heading_in_range(30.0, (350.0, 10.0), 10.0) and heading_in_range(19.0, (350.0, 10.0), 10.0)
    assert heading_in_range(230.0, (225.0, 270.0), 0.0) and not heading_in_range(300.0, (225.0, 270.0), 10.0)
    for heading in (0.0, 45.0, 300.0):
        assert np.isclose(heading_of(cam_from_enu_heading(heading)), heading)


def test_a_rotation_outside_the_prior_is_not_returned():
    rng = np.random.default_rng(1)
    r_true = cam_from_enu_heading(120.0)
    dirs = rng.normal(size=(40, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    bearings = dirs @ r_true.T
    from histscene.build.rigs import heading_in_range, heading_of

    def facing(lo, hi):
        return lambda r: heading_in_range(heading_of(r), (lo, hi), 5.0)

    r, inl = rotation_at_centre(bearings, dirs, max_angle_rad=0.01, iterations=100, rng=rng, allowed=facing(100, 140))
    assert r is not None and inl.all()
    r, inl = rotation_at_centre(bearings, dirs, max_angle_rad=0.01, iterations=100, rng=rng, allowed=facing(225, 270))
    assert r is None or inl.sum() < 3  # only chance hypotheses remain: no supported pose


def test_a_learned_features_database_maps_like_the_sift_one(panorama_scene, tmp_path):
    """learned.learned_database rewrites a database's features and matches; the known-pose mapper runs on it.

    The SIFT keypoints and verified matches of the fixture's own database are written back through the writer
    (as learned features would be): the mapping from the rewritten database must hold the frames as before.
    """
    from histscene.build import learned
    from histscene.build.known_poses import reconstruct_known_poses

    cfg, layout, _ = panorama_scene
    if not layout.database.exists():
        reconstruct.run(scene=cfg, layout=layout)
    db = pycolmap.Database.open(layout.database)
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        rng = np.random.default_rng(0)
        feats = {}
        for image_id, name in names.items():
            kp = np.asarray(db.read_keypoints(image_id), float)[:, :2]
            d = rng.normal(size=(len(kp), 128)).astype(np.float32)
            feats[name] = learned.Features(kp, d / np.linalg.norm(d, axis=1, keepdims=True), (W, H))
        pair_ids, geoms = db.read_two_view_geometries()
        matches = {}
        for pid, g in zip(pair_ids, geoms, strict=True):
            i1, i2 = (int(v) for v in pycolmap.pair_id_to_image_pair(pid))
            if len(g.inlier_matches):
                matches[(names[i2], names[i1])] = np.asarray(g.inlier_matches)[:, ::-1]  # reversed on purpose
    finally:
        db.close()
    info = learned.learned_database(layout.database, tmp_path / "learned.db", feats, matches)
    assert info["pairs"] == len(matches)
    check = pycolmap.Database.open(tmp_path / "learned.db")
    try:
        ids = {im.name: im.image_id for im in check.read_all_images()}
        (a, b), m = next(iter(matches.items()))
        got = np.asarray(check.read_two_view_geometry(ids[b], ids[a]).inlier_matches)
        np.testing.assert_array_equal(got, m[:, ::-1])
        np.testing.assert_allclose(np.asarray(check.read_keypoints(ids[a]))[:, :2], feats[a].kp, atol=1e-4)
    finally:
        check.close()
    manifest = pd.read_parquet(layout.manifest("contemporary"))
    origin = (cfg.origin.lat, cfg.origin.lon, cfg.origin.alt)
    kp_cfg = ReconstructConfig(known_poses=KnownPosesConfig(guided_matching=False))
    recon, _ = reconstruct_known_poses(tmp_path / "learned.db", manifest, origin, kp_cfg)
    assert recon.num_reg_images() >= 20 and recon.num_points3D() > 100


def test_the_default_features_map_panoramas_with_learned_matches_that_repeat_exactly(
    panorama_scene, tmp_path, published_weights
):
    """``features = "auto"`` with the published weights installed: a known-pose scene is mapped on ALIKED +
    LightGlue matches, and a rebuild from the images (no cached features) writes the same learned database."""
    import dataclasses
    import shutil
    import sqlite3

    from histscene.config import LearnedConfig

    cfg, layout, _ = panorama_scene
    cfg = dataclasses.replace(cfg, build=dataclasses.replace(cfg.build))
    learned = LearnedConfig(weights_dir=str(published_weights), max_keypoints=512, max_side=320)
    cfg.build.register = dataclasses.replace(cfg.build.register, learned=learned)
    assert cfg.build.reconstruct.features == "auto"
    rows = []
    for copy in ("a", "b"):
        here = SceneLayout(tmp_path / copy / "pano")
        here.dir.mkdir(parents=True)
        for part in ("images", "manifests"):
            shutil.copytree(layout.dir / part, here.dir / part)
        summary = reconstruct.run(scene=cfg, layout=here)
        con = sqlite3.connect(here.learned_database)
        try:
            rows.append({
                table: con.execute(f"SELECT * FROM {table} ORDER BY 1").fetchall()
                for table in ("images", "keypoints", "descriptors", "two_view_geometries")
            })  # fmt: skip
        finally:
            con.close()
    assert summary["features"] == "aliked-lightglue" and summary["features_choice"]["weights_installed"]
    assert summary["learned_matching"]["pairs"] > 0 and summary["registered"] >= 20
    assert not summary["heading_check"]["flagged"]
    assert rows[0] == rows[1]


def test_overlap_pairs_keep_facing_views_of_nearby_panoramas():
    from histscene.build import learned

    # A at the origin looks north; B 20 m north looks south (back at A's view); C 20 m south looks south
    rows = [
        ("a.jpg", "A", 0.0, None),
        ("b.jpg", "B", 180.0, None),
        ("c.jpg", "C", 180.0, None),
        ("d.jpg", "B", np.nan, [300.0, 30.0]),  # a heading range through north, away from A
    ]
    manifest = pd.DataFrame(
        {
            "path": [r[0] for r in rows],
            "extra": [
                __import__("json").dumps({"pano_id": r[1], **({"heading_range_deg": r[3]} if r[3] else {})})
                for r in rows
            ],
            "lat": 46.5,
            "lon": 6.6,
            "compass_deg": [r[2] for r in rows],
            "width": 640,
            "height": 480,
            "focal_px": 500.0,
            "sha256": [r[0] for r in rows],
        }
    )
    centres = {"pano:A": np.array([0.0, 0, 1.6]), "pano:B": np.array([0.0, 20, 1.6]), "pano:C": np.array([0, -20, 1.6])}
    pairs = set(learned.overlap_pairs(manifest, centres, max_distance_m=30.0))
    assert ("a.jpg", "b.jpg") in pairs  # they look at the same 20 m between them
    assert ("a.jpg", "c.jpg") not in pairs  # C looks away from everything A sees
    assert not any("c.jpg" in p and "b.jpg" in p for p in pairs)  # 40 m apart
    assert ("a.jpg", "d.jpg") in pairs  # D (range 300-30) looks north, beyond B: A sees that too


def test_rotations_can_be_held_at_the_headings(panorama_scene):
    """known_pose_refine_rotation=False: the panoramas keep the relative rotations their rigs start from (the
    sibling homographies' here, ``rotations_from_homographies``).

    The pose-prior adjustment first aligns the whole model to the GPS (one similarity), so every frame may turn
    by the same small rotation; no frame turns against another.
    """
    from histscene.build.known_poses import reconstruct_known_poses
    from histscene.build.pano_rotations import homography_rotations

    cfg, layout, _ = panorama_scene
    if not layout.database.exists():
        reconstruct.run(scene=cfg, layout=layout)
    manifest = pd.read_parquet(layout.manifest("contemporary"))
    origin = (cfg.origin.lat, cfg.origin.lon, cfg.origin.alt)
    start, _ = homography_rotations(
        layout.database, manifest, min_inliers=cfg.build.reconstruct.pano.sibling_min_inliers
    )
    heading = {p: h for p, h in zip(manifest["path"], manifest["compass_deg"], strict=True) if np.isfinite(h)}

    def turn_spread_deg(refine: bool) -> float:
        kp_cfg = ReconstructConfig(known_poses=KnownPosesConfig(guided_matching=False, refine_rotation=refine))
        recon, _ = reconstruct_known_poses(layout.database, manifest, origin, kp_cfg, rotations=start)
        turns = [
            # cam_from_world = cam_from_enu (at the start) @ enu_from_model: the model-wide rotation
            start[image.name].T @ image.cam_from_world().rotation.matrix()
            for image in recon.images.values()
            if image.has_pose and image.name in heading
        ]
        assert len(turns) >= 15
        angles = [np.arccos(np.clip((np.trace(t @ turns[0].T) - 1) / 2, -1, 1)) for t in turns]
        return float(np.degrees(max(angles)))

    assert turn_spread_deg(False) < 0.01
    assert turn_spread_deg(True) > 0.1  # refined, the frames move apart (bundle adjustment of noisy GPS + matches)


def test_a_frame_without_heading_joins_its_rig_at_its_best_siblings_rotation(panorama_scene, tmp_path):
    """rotations_from_best_sibling: p4_4 (recorded only as 285:315, truly 300°) gets its rotation from the
    homography to the p4 frame it shares the most matches with, and joins the p4 rig."""
    import shutil

    from histscene.build.pano_rotations import sibling_rotations
    from histscene.build.rigs import heading_of, write_pano_rigs

    cfg, layout, _ = panorama_scene
    if not layout.database.exists():
        reconstruct.run(scene=cfg, layout=layout)
    manifest = pd.read_parquet(layout.manifest("contemporary"))
    rotations = sibling_rotations(layout.database, manifest, min_inliers=30)
    p44 = next(p for p in manifest["path"] if p.endswith("p4_4.png"))
    assert set(rotations) == {p44}  # the one frame without a numeric heading
    recorded = dict(zip(manifest["path"], manifest["compass_deg"], strict=True))
    p40 = next(p for p in manifest["path"] if p.endswith("p4_0.png"))
    # relative to a sibling, the rotation is the true one (the panorama's ~1° heading error is shared)
    rel = rotations[p44] @ cam_from_enu_heading(recorded[p40]).T
    true_rel = cam_from_enu_heading(HEADINGS[4]) @ cam_from_enu_heading(HEADINGS[0]).T
    assert np.degrees(np.arccos(np.clip((np.trace(rel @ true_rel.T) - 1) / 2, -1, 1))) < 1.0
    assert abs((heading_of(rotations[p44]) - 300 + 180) % 360 - 180) < 4.0
    db = tmp_path / "rigs.db"
    shutil.copy(layout.database, db)
    with_sibling = write_pano_rigs(db, manifest, rotations=rotations)
    without = write_pano_rigs(db, manifest)
    assert with_sibling["images_in_rigs"] == without["images_in_rigs"] + 1
    assert with_sibling["rigs"] == without["rigs"]
    # without it, p4_4 is a frame of its own: registered at its panorama's centre, its rotation solved alone
    # (rotation_at_centre) and checked against its recorded range
    from histscene.build.known_poses import reconstruct_known_poses

    origin = (cfg.origin.lat, cfg.origin.lon, cfg.origin.alt)
    recon, info = reconstruct_known_poses(
        db, manifest, origin, ReconstructConfig(known_poses=KnownPosesConfig(guided_matching=False))
    )
    assert info["frames_registered_at_panorama_centre"] >= 1
    posed = {im.name for im in recon.images.values() if im.has_pose}
    assert p44 in posed


def test_known_pose_points_are_coloured_and_validation_scores_their_renders(panorama_scene):
    """The known-pose mapper's points take their colours from the images: a render of them is not black, so
    pose validation scores gradient NCC and Edge F1 (NaN on an all-black render) and the pre-screen can pass."""
    from histscene.build import align, register
    from histscene.config import ValidateConfig
    from histscene.io import load_model
    from histscene.review.validation import validate_poses

    cfg, layout, _ = panorama_scene
    summary = reconstruct.run(scene=cfg, layout=layout)
    model = load_model(layout, frame="model")
    colours = np.array([p.color for p in model.points3D.values()], int)
    assert summary["known_poses"]["points_coloured"] == int((colours.sum(1) > 0).sum()) > 0.95 * len(colours)
    align.run(scene=cfg, layout=layout)
    register.run(scene=cfg, layout=layout)
    validate_poses(layout, config=ValidateConfig(renderer="sparse", modern_sample=5))
    table = pd.read_parquet(layout.validation)
    modern = table[table.role == "contemporary"]
    assert len(modern) == 5 and (modern.status == "ok").all()
    assert np.isfinite(modern.grad_ncc).all() and np.isfinite(modern.edge_f1).all()
    assert (modern.prescreen == "accept").any()  # all-black renders: every pose refused
