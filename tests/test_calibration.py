"""The calibrated σ of a registered pose and the registration tiers (histscene/build/uncertainty.py, pose_solve).

Synthetic PnP problems with known 2-D noise: the 2σ interval of the calibrated σ covers the true error about as
often as it states, and σ is not inflated past use; the GPS alignment's resampled spread covers its true error;
tiers follow the σ bounds while every other rule still refuses; the split writes σ and tier into gt/test.json;
bad σ settings are refused naming the file and the key.
"""

import json

import numpy as np
import pandas as pd
import pytest

from histscene.build import split
from histscene.build.pose_solve import Registration, acceptance, tier
from histscene.build.refine import refine_pose_intrinsics
from histscene.build.register import TABLE_COLUMNS, to_row
from histscene.build.uncertainty import (
    Spread,
    _gravity_fit,
    alignment_spread,
    bootstrap_alignment,
    calibrated_sigma,
    combine,
)
from histscene.config import ConfigError, RegisterConfig, UncertaintyConfig, get_scene_config, parse_scene_config
from histscene.evaluation.groundtruth import load_ground_truth
from histscene.geometry import Pose, Sim3, look_at_cam_from_world, rotation_angle_deg
from histscene.layout import SceneLayout, write_json

W, H, F = 800, 600, 700.0


def _problem(rng, *, n=120, distance=30.0, noise_px=1.0):
    """A camera ``distance`` m from a 30 × 10 × 15 m block of points, their projections with Gaussian noise."""
    truth = look_at_cam_from_world(np.array([0.0, -distance, 2.0]), np.array([0.0, 0.0, 5.0]))
    pts = np.c_[rng.uniform(-15, 15, n), rng.uniform(-5, 5, n), rng.uniform(0, 15, n)]
    cam = truth.transform(pts)
    uv = F * cam[:, :2] / cam[:, 2:] + [W / 2, H / 2]
    return truth, pts, uv + rng.normal(0, noise_px, uv.shape)


def test_calibrated_sigma_covers_the_true_error_of_synthetic_pnp_as_stated():
    """25 problems at 1.5 px noise: 2σ covers the centre and rotation error of ≥ 80 % (Gaussian: ~95 %), and
    σ is not so large that it covers trivially (median error / σ ≥ 0.3)."""
    rng = np.random.default_rng(7)
    cfg = UncertaintyConfig(bootstrap_samples=12, seed=3)
    ratios = []
    for _ in range(25):
        truth, pts, uv = _problem(rng, noise_px=1.5)
        ref = refine_pose_intrinsics(uv, pts, truth, F, W, H)
        s = calibrated_sigma(
            uv, pts, ref.pose, ref.focal_px, W, H, cfg, covariance=(ref.centre_std_m, ref.rotation_std_deg)
        )
        assert s.bootstrap is not None and s.alignment is None
        assert s.centre_m >= s.covariance.centre_m and s.rotation_deg >= s.covariance.rotation_deg
        err_c = np.linalg.norm(ref.pose.centre - truth.centre)
        err_r = float(rotation_angle_deg(ref.pose.rotation, truth.rotation))
        ratios.append((err_c / s.centre_m, err_r / s.rotation_deg))
    ratios = np.array(ratios)
    assert (ratios <= 2).mean(0).min() >= 0.8, ratios
    assert np.median(ratios, 0).min() >= 0.3, ratios


def test_the_bootstrap_is_seeded_and_grows_with_the_noise():
    rng = np.random.default_rng(1)
    truth, pts, uv = _problem(rng, noise_px=0.5)
    cfg = UncertaintyConfig(bootstrap_samples=8)
    a = calibrated_sigma(uv, pts, truth, F, W, H, cfg, covariance=(0.0, 0.0))
    b = calibrated_sigma(uv, pts, truth, F, W, H, cfg, covariance=(0.0, 0.0))
    assert a == b
    noisy = uv + np.random.default_rng(2).normal(0, 4.0, uv.shape)
    c = calibrated_sigma(noisy, pts, truth, F, W, H, cfg, covariance=(0.0, 0.0))
    assert c.bootstrap.centre_m > 3 * a.bootstrap.centre_m


def test_the_sigma_within_the_model_leaves_the_alignment_out():
    rng = np.random.default_rng(5)
    truth, pts, uv = _problem(rng)
    yaw = np.radians(1.0)
    turn = Sim3(1.0, np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]), np.zeros(3))
    cfg = UncertaintyConfig(bootstrap_samples=6)
    s = calibrated_sigma(uv, pts, truth, F, W, H, cfg, covariance=(0.01, 0.01), alignment=[turn, turn.inverse()])
    assert s.alignment.rotation_deg == pytest.approx(1.0, rel=0.01)
    assert s.rotation_deg > 1.25 > s.model_rotation_deg  # inflation 1.25 × the alignment's 1° in the published σ
    assert s.model_rotation_deg == pytest.approx(1.25 * max(0.01, s.bootstrap.rotation_deg))


def test_combine_takes_the_larger_photo_term_adds_the_alignment_and_inflates():
    cfg = UncertaintyConfig(centre_inflation=2.0, rotation_inflation=1.5)
    c, r = combine(Spread(0.3, 0.2), Spread(0.4, 0.1), Spread(0.3, 0.0), cfg)
    assert c == pytest.approx(2.0 * 0.5) and r == pytest.approx(1.5 * 0.2)
    assert combine(Spread(float("inf"), 0.2), None, None, cfg)[0] == float("inf")
    assert combine(Spread(0.3, 0.2), None, None, cfg) == pytest.approx((0.6, 0.3))


def test_the_alignment_spread_covers_the_error_of_a_gps_fit():
    """GPS at 2.5 m per axis on 60 street cameras: the resampled fits' spread at a photo 60 m from their
    centroid covers the fitted alignment's true error there (2σ) in ≥ 80 % of 20 scenes."""
    rng = np.random.default_rng(4)
    covered = []
    for _ in range(20):
        centres = np.c_[rng.uniform(-40, 40, 60), rng.uniform(-40, 40, 60), np.full(60, 1.6)]
        rots = np.array([look_at_cam_from_world(c, c + [np.cos(a), np.sin(a), 0]).rotation
                         for c, a in zip(centres, rng.uniform(0, 2 * np.pi, 60), strict=True)])  # fmt: skip
        gps = centres + rng.normal(0, [2.5, 2.5, 0.0], centres.shape)
        heights = np.full(60, 1.6)
        fitted = _gravity_fit(centres, rots, gps, heights)  # enu_from_model with the model frame = the truth
        deltas = bootstrap_alignment(centres, rots, gps, heights, fitted, samples=48, seed=1)
        photo = look_at_cam_from_world(np.array([60.0, 0.0, 10.0]), np.array([0.0, 0.0, 5.0]))
        placed = fitted.transform_pose(photo)  # the photo as the fitted alignment puts it
        spread = alignment_spread(placed, deltas)
        err = np.linalg.norm(placed.centre - photo.centre)
        covered.append(err <= 2 * spread.centre_m)
        assert 0.05 < spread.centre_m < 5.0
    assert np.mean(covered) >= 0.8
    assert alignment_spread(placed, []) is None
    identity = [Sim3.identity()] * 5
    assert alignment_spread(placed, identity) == Spread(0.0, 0.0)


def _look(centre, target):
    return look_at_cam_from_world(np.asarray(centre, float), np.asarray(target, float))


def _record(**kw) -> Registration:
    pose = _look([0.0, 0, 1.6], [0.0, 10, 1.6])
    base = dict(
        width=640, height=480, num_inliers=200, inlier_ratio=0.5, reproj_rmse_px=1.0, focal_px=600.0,
        qvec_wxyz=pose.qvec_wxyz.tolist(), tvec=pose.translation.tolist(), centre_std_m=0.2, rotation_std_deg=0.1,
        depth_spread=0.3, distance_m=40.0,
    )  # fmt: skip
    base.update(kw)
    return Registration(**base)


@pytest.mark.parametrize(
    "sigma, metric, expected",
    [
        ((0.5, 0.5), True, "exact"),
        ((1.0, 1.0), True, "exact"),  # at the bound
        ((1.5, 0.5), True, "coarse"),
        ((0.5, 1.5), True, "coarse"),
        ((2.9, 2.9), True, "coarse"),
        ((2.9, 0.5), False, "exact"),  # a non-metric scene's centre σ is in model units: not judged
        ((3.5, 0.5), True, None),
        ((0.5, 3.5), True, None),
    ],
)
def test_the_tier_follows_the_calibrated_sigma_bounds(sigma, metric, expected):
    cfg = RegisterConfig()  # exact 1 m / 1°, coarse 3 m / 3°
    # the rule judges the σ within the model; the published σ (with the GPS alignment's term) may be larger
    rec = _record(model_sigma_center_m=sigma[0], model_sigma_rotation_deg=sigma[1], sigma_center_m=9.0,
                  sigma_rotation_deg=9.0)  # fmt: skip
    reasons = acceptance(rec, cfg, metric=metric, ground_z=0.0)
    if expected is None:
        assert len(reasons) == 1 and "the coarse tier's bound" in reasons[0], reasons
    else:
        assert reasons == [] and tier(rec, cfg, metric=metric) == expected


def test_a_pose_refused_for_another_reason_stays_refused_whatever_its_sigma():
    cfg = RegisterConfig()
    for bad in ({"depth_spread": 0.01}, {"num_inliers": 10}, {"reproj_rmse_px": 9.0}):
        rec = _record(model_sigma_center_m=0.3, model_sigma_rotation_deg=0.3, **bad)
        assert acceptance(rec, cfg, metric=True, ground_z=0.0)
    # the calibrated σ is what the rule judges; the refinement's σ only where none was made
    calibrated = _record(centre_std_m=0.2, model_sigma_center_m=1.8, model_sigma_rotation_deg=0.3)
    assert tier(calibrated, cfg, metric=True) == "coarse"
    assert tier(_record(centre_std_m=1.8), cfg, metric=True) == "coarse"
    # a refused record's table row has no tier and no pose
    row = to_row("h1", _record(status="refused", tier=None, sigma_center_m=9.0, sigma_rotation_deg=9.0), "enu")
    assert row["tier"] is None and np.isnan(row["qw"]) and row["sigma_center_m"] == 9.0


def _split_layout(tmp_path) -> tuple:
    scene = get_scene_config("demo-tiny")
    layout = SceneLayout(tmp_path / scene.name)
    (layout.dir / "manifests").mkdir(parents=True)
    ids = ["h0", "h1", "h2", "h3"]
    common = {"source": "local", "licence": "CC0"}
    pd.DataFrame({"image_id": ids, "path": [f"{i}.jpg" for i in ids], "role": "historic", **common}).to_parquet(
        layout.manifest("historic")
    )
    pd.DataFrame({"image_id": ["c0"], "path": ["c0.jpg"], "role": "contemporary", **common}).to_parquet(
        layout.manifest("contemporary")
    )
    write_json(layout.alignment, {"metric": True, "enu_from_model": Sim3.identity().to_dict()})
    recs = {
        "h0": _record(status="registered", tier="exact", sigma_center_m=0.6, sigma_rotation_deg=0.4),
        "h1": _record(status="registered", tier="coarse", sigma_center_m=2.2, sigma_rotation_deg=1.3),
        "h2": _record(status="refused", failure_reason="refused by the acceptance rule: weak perspective"),
        "h3": _record(status="registered"),  # a record from before the calibrated σ: no σ, no tier
    }
    for r in recs.values():
        r.camera_model, r.params = "SIMPLE_PINHOLE", [600.0, 320.0, 240.0]
    layout.registration.parent.mkdir(parents=True)
    table = pd.DataFrame([to_row(i, r, "enu") for i, r in recs.items()], columns=TABLE_COLUMNS)
    table.to_parquet(layout.registration)
    return scene, layout


def test_the_split_writes_sigma_and_tier_per_query_and_both_tiers_go_to_test(tmp_path):
    scene, layout = _split_layout(tmp_path)
    stats = split.run(scene=scene, layout=layout)
    gt = json.loads(layout.ground_truth("test").read_text())
    q = gt["queries"]
    assert sorted(q) == [f"{scene.name}/h0", f"{scene.name}/h1", f"{scene.name}/h3"]
    assert q[f"{scene.name}/h0"]["sigma_center_m"] == 0.6 and q[f"{scene.name}/h0"]["tier"] == "exact"
    assert q[f"{scene.name}/h1"]["sigma_rotation_deg"] == 1.3 and q[f"{scene.name}/h1"]["tier"] == "coarse"
    assert not {"sigma_center_m", "sigma_rotation_deg", "tier"} & set(q[f"{scene.name}/h3"])
    splits = json.loads(layout.splits.read_text())
    assert splits["train"] == ["h2"] and splits["test_tiers"] == {"h0": "exact", "h1": "coarse", "h3": None}
    assert stats["test_by_tier"] == {"exact": 1, "coarse": 1, "none": 1}
    # the evaluator reads them back
    truth = load_ground_truth(scene.name, root=tmp_path, split="test", truth="pipeline")
    order = {qid: i for i, qid in enumerate(truth.ids)}
    assert truth.sigma_center[order[f"{scene.name}/h1"]] == 2.2
    assert truth.tiers[order[f"{scene.name}/h0"]] == "exact" and truth.tiers[order[f"{scene.name}/h3"]] is None


def _toml(table: str, body: str) -> dict:
    import tomllib

    text = f'[scene]\nname = "x"\norigin = {{lat = 46.5, lon = 6.6}}\n[build.register.{table}]\n{body}\n'
    return tomllib.loads(text)


@pytest.mark.parametrize(
    "table, body, words",
    [
        ("acceptance", "coarse_max_centre_std_m = -1.0", "acceptance.coarse_max_centre_std_m -1.0 must be"),
        ("acceptance", "max_rotation_std_deg = 0.0", "acceptance.max_rotation_std_deg 0.0 must be"),
        ("acceptance", "coarse_max_rotation_std_deg = inf", "coarse_max_rotation_std_deg inf must be"),
        ("acceptance", "coarse_max_centre_std_m = 0.5", "coarse_max_centre_std_m 0.5 must be ≥ max_centre_std_m"),
        ("uncertainty", "centre_inflation = nan", "uncertainty.centre_inflation nan must be"),
        ("uncertainty", "rotation_inflation = -2.0", "uncertainty.rotation_inflation -2.0 must be"),
        ("uncertainty", "bootstrap_samples = -1", "uncertainty.bootstrap_samples -1 must be"),
        ("uncertainty", "bootstrap_samples = 1000000", "uncertainty.bootstrap_samples 1000000 must be"),
        ("uncertainty", 'bootstrap_samples = "many"', "uncertainty.bootstrap_samples: expected an integer"),
    ],
)
def test_bad_sigma_settings_are_refused_naming_the_file_and_key(table, body, words):
    with pytest.raises(ConfigError) as err:
        parse_scene_config(_toml(table, body), "scene.toml")
    assert "scene.toml" in str(err.value) and words in str(err.value), str(err.value)


def test_pose_helpers_keep_the_pose_frame():
    """A calibrated σ's alignment term is the spread of the ENU pose itself (not of the model-frame one)."""
    pose = Pose.from_centre(np.eye(3), np.array([100.0, 0.0, 0.0]))
    yaw = np.radians(0.5)
    turn = Sim3(1.0, np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]), np.zeros(3))
    spread = alignment_spread(pose, [turn, turn.inverse()])
    # ±0.5° about the origin moves a camera 100 m away by ±0.87 m and turns it by ±0.5°
    assert spread.centre_m == pytest.approx(100 * np.sin(yaw), rel=0.01)
    assert spread.rotation_deg == pytest.approx(0.5, rel=0.01)


def test_the_dataset_card_and_the_review_page_show_the_tiers(tmp_path):
    from histscene.review.page import page_data
    from histscene.sources.card import render_card

    scene, layout = _split_layout(tmp_path)
    split.run(scene=scene, layout=layout)
    card = render_card(scene, layout)
    assert "## Ground-truth tiers (test images)" in card and "| 1 | 1 | 1 |" in card
    layout.validation.parent.mkdir(parents=True, exist_ok=True)
    ids = ["h0", "h1", "h3"]
    pd.DataFrame({"image_id": ids, "role": "historic", "status": "ok", "renderer": "sparse"}).to_parquet(
        layout.validation
    )
    cards = {c["image_id"]: c for c in page_data(layout)["cards"]}
    assert cards["h1"]["tier"] == "coarse" and cards["h1"]["sigma_center_m"] == 2.2
    assert cards["h3"]["tier"] is None and cards["h3"]["sigma_center_m"] is None


def test_a_learned_feature_pose_is_coarse_only_where_its_inliers_span_enough_depth():
    """Learned poses on few depths (distant views) hide a focal / distance trade-off the calibration does not see:
    below ``acceptance.learned_coarse_min_depth_spread`` the rule they meet has the exact tier's σ bounds only;
    above it the coarse tier holds as on the SIFT path. The learned RMSE bound replaces the SIFT one."""
    from scipy.spatial.transform import Rotation

    from histscene.build.register import learned_rule
    from histscene.build.rigs import cam_from_enu_heading

    cfg = RegisterConfig()
    rule = learned_rule(cfg)
    a = rule.acceptance
    assert (a.coarse_max_centre_std_m, a.coarse_max_rotation_std_deg) == (3.0, 3.0)
    assert a.coarse_min_depth_spread == cfg.acceptance.learned_coarse_min_depth_spread == 0.1
    assert a.max_rmse_px == cfg.learned.max_rmse_px and cfg.acceptance.coarse_min_depth_spread == 0.0
    level = Rotation.from_matrix(cam_from_enu_heading(0.0)).as_quat(scalar_first=True).tolist()  # faces north

    def pose(spread: float) -> Registration:
        return Registration(
            width=640, height=480, num_inliers=400, inlier_ratio=0.6, reproj_rmse_px=1.5, focal_px=700.0,
            qvec_wxyz=level, tvec=[0.0, 0.0, 0.0], depth_spread=spread,
            model_sigma_center_m=2.5, model_sigma_rotation_deg=0.5,
        )  # fmt: skip

    wide, narrow = pose(0.3), pose(0.06)  # both above the rule's weak-perspective floor (5 %)
    for rec in (wide, narrow):  # the SIFT path: coarse, whatever the spread above the floor
        assert acceptance(rec, cfg, metric=True, ground_z=-1.6) == [] and tier(rec, cfg, metric=True) == "coarse"
    assert acceptance(wide, rule, metric=True, ground_z=-1.6) == [] and tier(wide, rule, metric=True) == "coarse"
    reasons = acceptance(narrow, rule, metric=True, ground_z=-1.6)
    assert len(reasons) == 1 and "camera centre uncertain (σ 2.50 m" in reasons[0]
    assert "the coarse tier needs the inliers' depths to span ≥ 10 % of their distance, these span 6.0 %" in reasons[0]
    exact = pose(0.06)
    exact.model_sigma_center_m = 0.8
    assert acceptance(exact, rule, metric=True, ground_z=-1.6) == [] and tier(exact, rule, metric=True) == "exact"
