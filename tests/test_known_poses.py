"""Known-pose reconstruction: rendered panoramas with noisy GPS and headings, through the real reconstruct stage."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pycolmap
import pytest
from PIL import Image

from histscene.build import align, ingest, reconstruct
from histscene.build.known_poses import can_use_known_poses
from histscene.build.rigs import cam_from_enu_heading
from histscene.build.run import local_scene_config
from histscene.demo import build_scene, render_view
from histscene.geometry import Pose, enu_to_geodetic, umeyama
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
            recorded = "225:270" if (p, j) == (4, 4) else f"{(heading + yaw_error) % 360:.2f}"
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
    names, got, want = [], [], []
    for image in model.images.values():
        if image.has_pose:
            name = image.name.split("local-")[-1]
            names.append(name)
            got.append(image.projection_center())
            want.append(truth[name])
    got, want = np.array(got), np.array(want)
    # frames of one panorama (its rig) keep one centre; p4_4 (heading range) is registered by PnP on its own
    for p in range(len(CENTRES)):
        members = [g for n, g in zip(names, got, strict=True) if n.startswith(f"p{p}_") and n != "p4_4.png"]
        if len(members) > 1:
            assert np.ptp(np.array(members), axis=0).max() < 0.3
    # the model keeps the true layout: no collapse (scale ~1), centres within the GPS noise after a similarity
    # (bundle adjustment leaves the gauge free, so the whole model may shift by the GPS noise)
    sim = umeyama(got, want, with_scale=True)
    assert 0.8 < sim.scale < 1.25  # free-gauge BA without GPS priors drifts in scale (docs/REGISTRATION.md)
    assert np.median(np.linalg.norm(sim.apply(got) - want, axis=1)) < 2.0  # GPS noise: 1 m per axis
    # ... and the align stage finds it metric
    align.run(scene=cfg, layout=layout)
    report = read_json(layout.alignment)
    assert report["metric"]
    assert report["residual_horizontal_m"]["median"] < 2.5
