"""Panorama grouping, stitch-aware pairs, focal self-calibration, retrieval matching and the acceptance rule."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pandas as pd
import pycolmap
import pytest

from histscene.build.pano_rotations import focal_from_rotation, yaw_from_rotation_homography
from histscene.build.point_index import PointIndex
from histscene.build.pose_solve import Registration, acceptance, feature_scale, solve_pose
from histscene.build.propagation import propagate
from histscene.build.rigs import cam_from_enu_heading, duplicate_primary, pano_groups, pano_pairs, write_pano_rigs
from histscene.config import RegisterConfig
from histscene.geometry import Pose


def _manifest(rows):
    return pd.DataFrame(rows, columns=["path", "lat", "lon", "extra", "sha256"])


def test_pano_groups_prefer_pano_id_then_gps_then_own_group():
    m = _manifest(
        [
            ("a.jpg", 46.0, 6.0, json.dumps({"pano_id": "P1"}), "1"),
            ("b.jpg", 46.1, 6.1, json.dumps({"pano_id": "P1"}), "2"),  # GPS differs, pano id wins
            ("c.jpg", 46.2, 6.2, None, "3"),
            ("d.jpg", 46.2, 6.2, None, "4"),  # same GPS as c: same panorama
            ("e.jpg", np.nan, np.nan, None, "5"),
        ]
    )
    g = pano_groups(m)
    assert g["a.jpg"] == g["b.jpg"] == "pano:P1"
    assert g["c.jpg"] == g["d.jpg"] != g["a.jpg"]
    assert g["e.jpg"] == "img:e.jpg"


def test_duplicate_primary_by_sha256():
    m = _manifest([("b.jpg", 0, 0, None, "x"), ("a.jpg", 0, 0, None, "x"), ("c.jpg", 0, 0, None, "y")])
    assert duplicate_primary(m) == {"b.jpg": "a.jpg"}


def test_pano_pairs_link_neighbouring_panoramas_not_far_ones():
    groups = {f"{p}{h}.jpg": p for p in "ABCD" for h in range(3)}
    groups["A0dup.jpg"] = "A"
    centres = {"A": np.array([0.0, 0, 0]), "B": np.array([5.0, 0, 0]), "C": np.array([11.0, 0, 0])}
    centres["D"] = np.array([500.0, 0, 0])  # beyond max_distance_m of everyone
    pairs = pano_pairs(groups, centres, {"A0dup.jpg": "A0.jpg"}, neighbours=1, max_distance_m=50)
    # inside a panorama: all pairs
    assert ("A0.jpg", "A1.jpg") in pairs and ("D1.jpg", "D2.jpg") in pairs
    # A's nearest is B, C's nearest is B: all frames of both linked
    assert all((f"A{i}.jpg", f"B{j}.jpg") in pairs for i in range(3) for j in range(3))
    assert ("B0.jpg", "C2.jpg") in pairs
    # A and C are not neighbours (neighbours=1), D is too far from everyone
    assert not any("D" in a and "D" not in b or "D" in b and "D" not in a for a, b in pairs)
    assert ("A0.jpg", "C0.jpg") not in pairs
    # a duplicate is paired with its primary only
    assert [p for p in pairs if "A0dup.jpg" in p] == [("A0.jpg", "A0dup.jpg")]


def _yaw(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


@pytest.mark.parametrize("f_true", [320.0, 555.0, 900.0])
def test_focal_from_rotation_recovers_focal(f_true):
    w, h = 640, 480
    k = np.array([[f_true, 0, w / 2], [0, f_true, h / 2], [0, 0, 1]])
    rot = _yaw(45) @ np.array(cv2.Rodrigues(np.array([0.02, 0.0, 0.01]))[0])
    hom = k @ rot @ np.linalg.inv(k)
    assert focal_from_rotation(hom * 3.7, w, h) == pytest.approx(f_true, rel=1e-3)


def test_focal_from_rotation_rejects_non_rotation():
    hom = np.array([[1.0, 0.4, 30], [0.0, 1.7, -20], [0.0, 0.0, 1.0]])  # shear + anisotropic scale
    assert np.isnan(focal_from_rotation(hom, 640, 480))


def _project(pose, f, c, pts):
    cam = pose.transform(pts)
    return f * cam[:, :2] / cam[:, 2:3] + c


def _look(centre, target):
    z = target - centre
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    r = np.stack([x, y, z])
    return Pose(r, -r @ centre)


def test_retrieval_matching_recovers_correspondences_and_pose():
    """Two model frames and a query view of one facade: verified pairwise matches give the true 2-D/3-D pairs."""
    rng = np.random.default_rng(0)
    n = 400
    pts = np.c_[rng.uniform(-10, 10, n), np.full(n, 20.0), rng.uniform(0, 12, n)]  # a facade at y = 20 m
    pts[:, 1] += rng.uniform(-2, 2, n)  # relief, so the fundamental matrix is not degenerate
    desc = rng.integers(0, 255, (n, 128)).astype(np.uint8)
    f, c = 500.0, np.array([320.0, 240.0])
    frame_poses = {
        1: _look(np.array([-3.0, 0, 1.6]), np.array([0, 20, 5.0])),
        2: _look(np.array([3.0, 0, 1.6]), np.array([0, 20, 5.0])),
    }
    frames = {}
    obs_d, obs_p, obs_i = [], [], []
    for iid, pose in frame_poses.items():
        kp = _project(pose, f, c, pts)
        noise_kp = rng.uniform(0, 640, (200, 2))
        noise_d = rng.integers(0, 255, (200, 128)).astype(np.uint8)
        d = np.clip(desc.astype(int) + rng.integers(-4, 5, desc.shape), 0, 255).astype(np.uint8)
        frames[iid] = (np.r_[kp, noise_kp], np.r_[d, noise_d], np.r_[np.arange(n), -np.ones(200, int)])
        obs_d.append(d)
        obs_p.append(np.arange(n))
        obs_i.append(np.full(n, iid))
    descriptors = np.concatenate(obs_d).astype(np.float32)
    matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
    matcher.add([descriptors])
    matcher.train()
    index = PointIndex(descriptors, np.concatenate(obs_p), np.concatenate(obs_i), dict(enumerate(pts)), matcher, frames)
    truth = _look(np.array([0.5, -4.0, 2.0]), np.array([0, 20, 6.0]))
    q_kp = _project(truth, 600.0, c, pts) + rng.normal(0, 0.5, (n, 2))
    q_desc = np.clip(desc.astype(int) + rng.integers(-6, 7, desc.shape), 0, 255).astype(np.uint8)
    cfg = RegisterConfig()
    top = index.retrieve(q_desc, top_k=2)
    assert sorted(top) == [1, 2]
    q, pids, stats = index.match_frames(q_kp, q_desc, top, cfg)
    assert stats["frames_verified"] == 2
    assert len(q) > 0.8 * n
    assert np.mean(q == pids) > 0.99  # query feature i is point i by construction


def _rec(**kw):
    base = {
        "num_inliers": 100,
        "inlier_ratio": 0.5,
        "reproj_rmse_px": 1.0,
        "focal_px": 800.0,
        "width": 640,
        "height": 480,
        "qvec_wxyz": [1.0, 0, 0, 0],
        "tvec": [0, 0, 0],
        "rotation_std_deg": 0.1,
        "centre_std_m": 0.2,
    }
    base.update(kw)
    return base


def test_acceptance_rule_refuses_each_failure_reason():
    cfg = RegisterConfig()
    # camera at the origin looking along +z: OpenCV z forward maps to ENU up -> "looks at the sky"
    level = _look(np.array([0.0, 0, 1.6]), np.array([0.0, 10, 1.6]))
    good = _rec(qvec_wxyz=level.qvec_wxyz.tolist(), tvec=level.translation.tolist())
    assert acceptance(Registration(**good), cfg, metric=True, ground_z=0.0) == []
    cases = {
        "inliers": {"num_inliers": 10},
        "inlier ratio": {"inlier_ratio": 0.05},
        "RMSE": {"reproj_rmse_px": 9.0},
        "focal": {"focal_px": 50.0},
        "rotation uncertain": {"rotation_std_deg": 5.0},  # beyond the coarse tier's 3°
        "centre uncertain": {"centre_std_m": 4.0},  # beyond the coarse tier's 3 m
        "weak perspective": {"depth_spread": 0.01},
    }
    for word, change in cases.items():
        reasons = acceptance(Registration(**{**good, **change}), cfg, metric=True, ground_z=0.0)
        assert len(reasons) == 1 and word in reasons[0], (word, reasons)
    # a distant view's centre σ is also given relative to its distance, so a reader sees why it is uncertain
    reasons = acceptance(
        Registration(**{**good, "centre_std_m": 4.0, "distance_m": 80.0}), cfg, metric=True, ground_z=0.0
    )
    assert reasons == [
        "camera centre uncertain (σ 4.00 m, 5.0 % of its 80 m distance > 3.0 m, the coarse tier's bound)"
    ]
    below = _look(np.array([0.0, 0, -20.0]), np.array([0.0, 10, -20.0]))
    bad = {**good, "qvec_wxyz": below.qvec_wxyz.tolist(), "tvec": below.translation.tolist()}
    assert any("above the ground" in r for r in acceptance(Registration(**bad), cfg, metric=True, ground_z=0.0))


def test_the_sky_and_focal_bounds_are_the_configured_ones():
    """A view 70° above the horizon is refused at the default 60° and accepted with max_elevation_deg = 75;
    a focal length of 0.25× the image size is refused at the default 0.3× and accepted with 0.2×."""
    from histscene.config import AcceptanceConfig

    up = _look(np.array([0.0, 0, 1.6]), np.array([0.0, 10 * np.cos(np.radians(70)), 1.6 + 10 * np.sin(np.radians(70))]))
    rec = Registration(**_rec(qvec_wxyz=up.qvec_wxyz.tolist(), tvec=up.translation.tolist()))
    assert acceptance(rec, RegisterConfig(), metric=True, ground_z=0.0) == ["looks 70° above the horizon"]
    loose = RegisterConfig(acceptance=AcceptanceConfig(max_elevation_deg=75.0))
    assert acceptance(rec, loose, metric=True, ground_z=0.0) == []
    assert acceptance(rec, RegisterConfig(), metric=False, ground_z=0.0) == []  # no up direction without metric
    level = _look(np.array([0.0, 0, 1.6]), np.array([0.0, 10, 1.6]))
    wide = Registration(**_rec(qvec_wxyz=level.qvec_wxyz.tolist(), tvec=level.translation.tolist(), focal_px=160.0))
    assert acceptance(wide, RegisterConfig(), metric=True, ground_z=0.0) == [
        "focal length 160 px is 0.25× the image size"
    ]
    wider = RegisterConfig(acceptance=AcceptanceConfig(min_focal_ratio=0.2))
    assert acceptance(wide, wider, metric=True, ground_z=0.0) == []


def test_a_registration_record_round_trips_through_its_json_and_refuses_unknown_fields():
    rec = Registration(width=640, height=480, status="refused", failure_reason="x", num_inliers=12, via={"a": 3})
    data = rec.to_json()
    assert "qvec_wxyz" not in data and data["via"] == {"a": 3}  # unset fields are left out of the file
    assert Registration.from_json(json.loads(json.dumps(data))) == rec
    with pytest.raises(ValueError, match="work/x.json: unknown registration field"):
        Registration.from_json({**data, "bogus": 1}, "work/x.json")


def test_a_pose_looking_at_the_sky_is_refused():
    """A metric pose whose optical axis points more than 60° (the default max_elevation_deg) above the horizon
    is refused (a photo of a landmark is not taken looking at the sky: such a pose is a PnP solution through the
    wrong side of the points); up to that bound it is kept."""
    cfg = RegisterConfig()
    centre = np.array([0.0, 0, 1.6])
    for elevation_deg, refused in ((0, False), (59, False), (61, True), (80, True)):
        e = np.radians(elevation_deg)
        pose = _look(centre, centre + 10 * np.array([0.0, np.cos(e), np.sin(e)]))
        rec = _rec(qvec_wxyz=pose.qvec_wxyz.tolist(), tvec=pose.translation.tolist())
        reasons = acceptance(Registration(**rec), cfg, metric=True, ground_z=0.0)
        if refused:
            assert len(reasons) == 1 and "above the horizon" in reasons[0], (elevation_deg, reasons)
        else:
            assert reasons == [], (elevation_deg, reasons)


def test_the_rmse_bound_is_in_the_pixels_the_features_were_detected_in():
    """A scan stored at 2048 px whose features were detected at 1024 px is judged like the same scan at 1024 px."""
    cfg = RegisterConfig()
    level = _look(np.array([0.0, 0, 1.6]), np.array([0.0, 10, 1.6]))
    pose = {"qvec_wxyz": level.qvec_wxyz.tolist(), "tvec": level.translation.tolist()}
    assert feature_scale(2048, 1536, 1024) == 2.0 and feature_scale(640, 480, 1024) == 1.0
    small = _rec(**pose, reproj_rmse_px=2.5, focal_px=800.0, width=1024, height=768)
    large = _rec(**pose, reproj_rmse_px=5.0, focal_px=1600.0, width=2048, height=1536, feature_scale=2.0)
    assert acceptance(Registration(**small), cfg, metric=True, ground_z=0.0) == []
    assert acceptance(Registration(**large), cfg, metric=True, ground_z=0.0) == []
    # without the scale (features detected at full resolution) 5 px is over the 3 px bound
    reasons = acceptance(Registration(**{**large, "feature_scale": 1.0}), cfg, metric=True, ground_z=0.0)
    assert len(reasons) == 1 and "RMSE" in reasons[0]
    reasons = acceptance(Registration(**{**large, "reproj_rmse_px": 7.0}), cfg, metric=True, ground_z=0.0)
    assert len(reasons) == 1 and "3.50 px at the features' scale" in reasons[0]


def _facade_index(rng, n: int):
    """A model of n points on a facade with relief (y ~ 20 m), observed by two frames with noisy descriptors."""
    pts = np.c_[rng.uniform(-10, 10, n), 20.0 + rng.uniform(-3, 3, n), rng.uniform(0, 12, n)]
    desc = rng.integers(0, 255, (n, 128)).astype(np.uint8)
    obs = [np.clip(desc.astype(int) + rng.integers(-4, 5, desc.shape), 0, 255) for _ in range(2)]
    descriptors = np.concatenate(obs).astype(np.float32)
    matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
    index = PointIndex(descriptors, np.r_[np.arange(n), np.arange(n)], np.r_[np.full(n, 1), np.full(n, 2)],
                       dict(enumerate(pts)), matcher)  # fmt: skip
    return pts, desc, index


def test_guided_matching_finds_the_true_correspondences_near_a_pose_and_few_near_a_wrong_one():
    rng = np.random.default_rng(3)
    n = 600
    pts, desc, index = _facade_index(rng, n)
    truth = _look(np.array([1.0, -6.0, 2.0]), np.array([0, 20, 6.0]))
    c = np.array([320.0, 240.0])
    kp = np.r_[_project(truth, 700.0, c, pts) + rng.normal(0, 0.5, (n, 2)), rng.uniform(0, 640, (300, 2))]
    q_desc = np.r_[np.clip(desc.astype(int) + rng.integers(-6, 7, desc.shape), 0, 255),
                   rng.integers(0, 255, (300, 128))].astype(np.uint8)  # fmt: skip
    q, pid, stats = index.guided_match(kp, q_desc, truth, (700.0, 320.0, 240.0), (640, 480),
                                       radius_px=4.0, ratio=0.9, max_distance=200.0)  # fmt: skip
    inside = (kp[:n, 0] >= 0) & (kp[:n, 0] < 640) & (kp[:n, 1] >= 0) & (kp[:n, 1] < 480)
    assert len(q) > 0.95 * inside.sum() and np.mean(q == pid) > 0.99
    wrong = _look(np.array([1.0, -6.0, 2.0]), np.array([1.5, 20, 6.0]))  # turned ~1.6 degrees: ~20 px off
    q, pid, _ = index.guided_match(kp, q_desc, wrong, (700.0, 320.0, 240.0), (640, 480),
                                   radius_px=4.0, ratio=0.9, max_distance=200.0)  # fmt: skip
    assert np.sum(q == pid) < 0.05 * n


def test_solve_pose_with_guided_matching_grows_a_few_direct_matches_to_the_whole_view():
    """40 direct 2-D/3-D matches register the photo; guided matching then finds the other visible points,
    and the rule still judges the 40 direct ones."""
    rng = np.random.default_rng(4)
    n = 600
    pts, desc, index = _facade_index(rng, n)
    truth = _look(np.array([-1.0, -7.0, 1.7]), np.array([0.5, 20, 5.0]))
    c = np.array([320.0, 240.0])
    kp = _project(truth, 650.0, c, pts) + rng.normal(0, 0.5, (n, 2))
    q_desc = np.clip(desc.astype(int) + rng.integers(-6, 7, desc.shape), 0, 255).astype(np.uint8)
    direct = np.arange(40)
    cfg = RegisterConfig()
    plain = solve_pose(Registration(width=640, height=480), kp, direct, direct, index, cfg, metric=True, ground_z=0.0)
    keep: dict = {}
    rec = solve_pose(Registration(width=640, height=480), kp, direct, direct, index, cfg, metric=True, ground_z=0.0,
                     keep=keep, desc=q_desc)  # fmt: skip
    assert plain.num_pose_inliers == 40 and plain.guided_rounds is None
    assert rec.status == "registered", rec.failure_reason
    assert rec.num_inliers == 40 and rec.num_pose_inliers > 0.8 * n
    assert np.mean(keep["inlier_q"] == keep["inlier_pid"]) > 0.99
    err = np.linalg.norm(rec.pose().centre - truth.centre)
    assert err < 0.3 and err < np.linalg.norm(plain.pose().centre - truth.centre)
    assert rec.centre_std_m < 0.5 * plain.centre_std_m


def test_propagation_registers_a_photo_through_a_registered_historic_photo():
    """A photo with too few direct 2-D/3-D matches to register alone gets tracks from a registered photo;
    without direct matches that agree (anchoring not validated) the same pose is refused."""
    rng = np.random.default_rng(1)
    n = 400
    pts = np.c_[rng.uniform(-10, 10, n), 20.0 + rng.uniform(-2, 2, n), rng.uniform(0, 12, n)]
    desc = rng.integers(0, 255, (n, 128)).astype(np.uint8)
    c = np.array([320.0, 240.0])

    def noisy(d):
        return np.clip(d.astype(int) + rng.integers(-5, 6, d.shape), 0, 255).astype(np.uint8)

    src_pose = _look(np.array([-2.0, -3.0, 1.8]), np.array([0, 20, 5.0]))
    tgt_pose = _look(np.array([2.5, -5.0, 2.0]), np.array([1.0, 20, 6.0]))
    keeps = {
        "src": {
            "kp": _project(src_pose, 600.0, c, pts),
            "desc": noisy(desc),
            "inlier_q": np.arange(n),
            "inlier_pid": np.arange(n),
        },
        "tgt": {
            "kp": _project(tgt_pose, 700.0, c, pts) + rng.normal(0, 0.5, (n, 2)),
            "desc": noisy(desc),
            "q": np.arange(20),  # 20 direct matches: fewer than the 30 inliers a pose needs
            "pid": np.arange(20),
        },
    }
    records = {
        "src": Registration(width=640, height=480, status="registered"),
        "tgt": Registration(width=640, height=480),
    }
    unanchored = {k: dict(v) for k, v in keeps.items()}
    unanchored["tgt"].update(q=np.zeros(0, int), pid=np.zeros(0, int))
    matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
    index = PointIndex(np.zeros((0, 128), np.float32), np.zeros(0, int), np.zeros(0, int), dict(enumerate(pts)),
                       matcher)  # fmt: skip
    added = propagate(keeps, records, index, RegisterConfig(), metric=True, ground_z=0.0)
    rec = records["tgt"]
    assert added == 1 and rec.status == "registered", rec.failure_reason
    assert np.linalg.norm(rec.pose().centre - tgt_pose.centre) < 0.3
    assert rec.focal_px == pytest.approx(700.0, rel=0.02)
    assert rec.via["src"] > 0.8 * n
    assert len(keeps["tgt"]["inlier_q"]) > 0.8 * n  # it can anchor others in the next round
    assert rec.direct_inliers == 20

    records = {
        "src": Registration(width=640, height=480, status="registered"),
        "tgt": Registration(width=640, height=480),
    }
    assert propagate(unanchored, records, index, RegisterConfig(), metric=True, ground_z=0.0) == 0
    assert records["tgt"].propagation_failure is not None and "direct" in records["tgt"].propagation_failure


def test_propagation_refuses_when_the_carried_tracks_are_inconsistent():
    """Tracks carried over from a photo whose 'inliers' point at random 3-D points give no accepted pose."""
    rng = np.random.default_rng(2)
    n = 300
    pts = np.c_[rng.uniform(-10, 10, n), 20.0 + rng.uniform(-2, 2, n), rng.uniform(0, 12, n)]
    desc = rng.integers(0, 255, (n, 128)).astype(np.uint8)
    c = np.array([320.0, 240.0])
    src_pose = _look(np.array([-2.0, -3.0, 1.8]), np.array([0, 20, 5.0]))
    tgt_pose = _look(np.array([2.5, -5.0, 2.0]), np.array([1.0, 20, 6.0]))
    keeps = {
        "src": {
            "kp": _project(src_pose, 600.0, c, pts),
            "desc": desc,
            "inlier_q": np.arange(n),
            "inlier_pid": rng.permutation(n),
        },  # fmt: skip
        "tgt": {"kp": _project(tgt_pose, 700.0, c, pts), "desc": desc, "q": np.zeros(0, int), "pid": np.zeros(0, int)},
    }
    records = {
        "src": Registration(width=640, height=480, status="registered"),
        "tgt": Registration(width=640, height=480),
    }
    matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
    index = PointIndex(np.zeros((0, 128), np.float32), np.zeros(0, int), np.zeros(0, int), dict(enumerate(pts)),
                       matcher)  # fmt: skip
    assert propagate(keeps, records, index, RegisterConfig(), metric=True, ground_z=0.0) == 0
    assert records["tgt"].status != "registered"


def test_cam_from_enu_heading_looks_along_the_heading():
    for h, look in ((0, [0, 1, 0]), (90, [1, 0, 0]), (180, [0, -1, 0])):
        r = cam_from_enu_heading(h)
        assert np.allclose(r.T @ [0, 0, 1], look, atol=1e-12)  # optical axis in ENU
        assert np.allclose(r.T @ [0, 1, 0], [0, 0, -1])  # image y points down
        assert np.isclose(np.linalg.det(r), 1.0)


def test_write_pano_rigs_groups_frames_with_heading_rotations(tmp_path):
    db_path = tmp_path / "database.db"
    db = pycolmap.Database.open(db_path)
    names = ["p0.jpg", "p1.jpg", "p2.jpg", "q0.jpg", "q1.jpg", "lone.jpg"]
    for name in names:
        cam = pycolmap.Camera.create_from_model_name(0, "SIMPLE_RADIAL", 320.0, 640, 640)
        cam.camera_id = db.write_camera(cam)
        db.write_image(pycolmap.Image(name=name, camera_id=cam.camera_id))
    db.close()
    manifest = pd.DataFrame(
        {
            "path": names,
            "lat": [46.0] * 3 + [46.001] * 2 + [46.002],
            "lon": [6.0] * 6,
            "extra": [json.dumps({"pano_id": "P"})] * 3 + [json.dumps({"pano_id": "Q"})] * 2 + [None],
            "compass_deg": [0.0, 90.0, 180.0, 45.0, np.nan, 10.0],  # q1 has no heading: not in a rig
        }
    )
    out = write_pano_rigs(db_path, manifest)
    assert out == {"rigs": 1, "images_in_rigs": 3, "images_alone": 3}
    db = pycolmap.Database.open(db_path)
    try:
        images = {im.name: im for im in db.read_all_images()}
        frames = db.read_all_frames()
        rigs = {r.rig_id: r for r in db.read_all_rigs()}
    finally:
        db.close()
    assert len(frames) == 4  # the P rig + three trivial frames
    big = next(f for f in frames if f.num_data_ids() == 3)
    rig = rigs[big.rig_id]
    assert rig.ref_sensor_id.id == images["p0.jpg"].camera_id
    for name, heading in (("p1.jpg", 90.0), ("p2.jpg", 180.0)):
        sensor = pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=images[name].camera_id)
        rel = np.asarray(rig.sensor_from_rig(sensor).rotation.matrix())
        assert np.allclose(rel, cam_from_enu_heading(heading) @ cam_from_enu_heading(0.0).T, atol=1e-9)


@pytest.mark.parametrize(("h1", "h2"), [(0.0, 45.0), (180.0, 247.5), (315.0, 10.0)])
def test_yaw_from_rotation_homography_gives_the_heading_change(h1, h2):
    f, w, h = 321.0, 640, 640
    k = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    rel = cam_from_enu_heading(h2) @ cam_from_enu_heading(h1).T  # cam2_from_cam1
    hom = k @ rel @ np.linalg.inv(k)
    delta = (h2 - h1 + 180) % 360 - 180
    assert yaw_from_rotation_homography(hom * 0.5, f, w, h) == pytest.approx(delta, abs=1e-6)
    tilted = k @ rel @ np.array(cv2.Rodrigues(np.array([0.5, 0.0, 0.0]))[0]) @ np.linalg.inv(k)
    assert np.isnan(yaw_from_rotation_homography(tilted, f, w, h))  # 29° of pitch is no pure yaw
