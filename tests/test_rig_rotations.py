"""Rotations of panorama frames from their sibling homographies (pano_rotations.panorama_rotations,
pano_rotations.homography_rotations): relative rotations averaged, the vertical taken from their common axis."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pycolmap
from PIL import Image
from scipy.spatial.transform import Rotation

from histscene.build.pano_rotations import homography_rotations, panorama_rotations
from histscene.build.rigs import cam_from_enu_heading
from histscene.build.sfm_features import extraction_options
from histscene.demo import build_scene, render_view
from histscene.geometry import Pose, rotation_angle_deg


def _angle(r: np.ndarray) -> float:
    return float(rotation_angle_deg(np.eye(3), r))


def _pitched(heading_deg: float, pitch_deg: float) -> np.ndarray:
    """cam_from_enu of a camera at ``heading_deg`` whose optical axis is ``pitch_deg`` above the horizon."""
    return Rotation.from_euler("x", -pitch_deg, degrees=True).as_matrix() @ cam_from_enu_heading(heading_deg)


def _edges(truth: dict[str, np.ndarray], pairs, rng, noise_deg=0.05):
    out = {}
    for a, b in pairs:
        noise = Rotation.from_rotvec(rng.normal(0, np.radians(noise_deg), 3)).as_matrix()
        out[(a, b)] = (noise @ truth[b] @ truth[a].T, 300)
    return out


def test_pitched_frames_are_recovered_with_their_pitch_and_the_recorded_yaw():
    rng = np.random.default_rng(0)
    headings = [0, 45, 90, 135, 180, 225, 270, 315]
    truth = {f"f{i}": _pitched(h, 20.0) for i, h in enumerate(headings)}
    recorded = {f"f{i}": cam_from_enu_heading(h) for i, h in enumerate(headings)}  # level: the pitch is unknown
    pairs = [(f"f{i}", f"f{(i + d) % 8}") for i in range(8) for d in (1, 2)]
    rot, diag = panorama_rotations(_edges(truth, pairs, rng), recorded)
    assert set(rot) == set(truth)
    assert max(_angle(rot[n] @ truth[n].T) for n in truth) < 0.5
    assert np.allclose(diag["elevation_deg"], 20.0, atol=0.5)
    # the level rotations of the headings are 20° off every frame
    assert min(diag["change_from_recorded_deg"]) > 19.0


def test_a_frame_whose_recorded_heading_is_wrong_is_placed_where_its_homographies_say():
    rng = np.random.default_rng(1)
    headings = [0, 60, 120, 180, 240, 300]
    truth = {f"f{i}": cam_from_enu_heading(h) for i, h in enumerate(headings)}
    recorded = dict(truth)
    recorded["f2"] = cam_from_enu_heading(135.0)  # 15° off
    pairs = [(f"f{i}", f"f{(i + 1) % 6}") for i in range(6)]
    rot, diag = panorama_rotations(_edges(truth, pairs, rng), recorded)
    assert _angle(rot["f2"] @ truth["f2"].T) < 3.5  # the 15° error spread over six frames as one yaw
    rel = rot["f2"] @ rot["f1"].T
    assert _angle(rel @ (truth["f2"] @ truth["f1"].T).T) < 0.3
    assert abs(diag["elevation_deg"][0]) < 0.5


def test_a_disagreeing_pair_is_dropped_and_a_component_without_recorded_heading_left_out():
    rng = np.random.default_rng(2)
    headings = [0, 45, 90, 135]
    truth = {f"f{i}": cam_from_enu_heading(h) for i, h in enumerate(headings)}
    truth.update({"g0": cam_from_enu_heading(10), "g1": cam_from_enu_heading(70)})
    pairs = [("f0", "f1"), ("f1", "f2"), ("f2", "f3"), ("f0", "f2"), ("f1", "f3"), ("g0", "g1")]
    edges = _edges(truth, pairs, rng)
    wrong, w = edges[("f0", "f2")]
    edges[("f0", "f2")] = (Rotation.from_euler("y", 12, degrees=True).as_matrix() @ wrong, 50)
    recorded = {n: truth[n] for n in ("f0", "f1", "f2", "f3")}
    rot, diag = panorama_rotations(edges, recorded)
    assert diag["pairs_dropped"] == 1 and diag["pair_residual_deg_max"] < 0.5
    assert set(rot) == {"f0", "f1", "f2", "f3"}
    assert max(_angle(rot[n] @ truth[n].T) for n in rot) < 0.5


def test_rendered_pitched_panorama_frames_give_their_pitch_through_the_database(tmp_path):
    """The real path: frames rendered from one centre at 20° pitch, SIFT-matched by pycolmap, homographies
    refitted from the database; the averaged rotations put every frame within a degree of its true one."""
    world = build_scene(0)
    w, h, f = 320, 240, 160.0
    k = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    centre = np.array([0.0, -20.0, 1.6])
    images = tmp_path / "images"
    images.mkdir()
    headings = [330.0, 0.0, 30.0]
    truth, rows = {}, []
    for j, heading in enumerate(headings):
        name = f"p_{j}.png"
        r = _pitched(heading, 20.0)
        Image.fromarray(render_view(world, Pose.from_centre(r, centre), k, w, h)["rgb"]).save(images / name)
        truth[name] = r
        rows.append({"path": name, "lat": 46.52, "lon": 6.63, "compass_deg": heading, "extra": '{"pano_id": "P"}'})
    manifest = pd.DataFrame(rows)
    db = tmp_path / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_PINHOLE"
    reader.camera_params = f"{f},{w / 2},{h / 2}"
    pycolmap.extract_features(
        db, images, reader_options=reader, camera_mode=pycolmap.CameraMode.PER_IMAGE,
        extraction_options=extraction_options(max_image_size=320, max_num_features=2048),
    )  # fmt: skip
    pycolmap.match_exhaustive(db)
    rot, summary = homography_rotations(db, manifest, min_inliers=30)
    assert summary["frames"] == 3 and summary["sibling_pairs"] >= 2
    assert max(_angle(rot[n] @ truth[n].T) for n in truth) < 1.0
    assert abs(summary["elevation_deg"]["median"] - 20.0) < 1.0
