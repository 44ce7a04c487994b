"""Joint registration (histscene.build.joint): a historic sub-model attached to a fixed model in one adjustment.

A synthetic scene with known poses: a facade of random 3-D points, part of them in the fixed contemporary
("street") model, historic cameras 30 m in front with unknown focal lengths and noisy projections, SIFT-like
descriptors per 3-D point. Each photo has only a few correct cross-temporal correspondences, too few to be
registered alone; together they are.
"""

from __future__ import annotations

import numpy as np
import pytest

from histscene.build.joint import attach, combine, reconstruct_submodels, register_jointly
from histscene.build.pose_solve import Registration
from histscene.config import RegisterConfig
from histscene.geometry import look_at_cam_from_world, pose_from_rigid3d, rotation_angle_deg

W, H = 800, 600


def _scene(n_photos=5, *, n_correct=15, n_wrong=25, shifted_photo=None, random_pids=False, seed=0):
    """(keeps, records, street_xyz, true poses) of a synthetic scene (ENU metres; ground at z = 0)."""
    rng = np.random.default_rng(seed)
    n_pts = 900
    xyz = np.c_[rng.uniform(-12, 12, n_pts), rng.uniform(-3, 3, n_pts), rng.uniform(0, 12, n_pts)]
    street = np.arange(n_pts) < 450  # half of the points are in the contemporary model
    street_xyz = {int(i): xyz[i] for i in np.flatnonzero(street)}
    street_ids = np.flatnonzero(street)
    base = rng.normal(0, 1, (n_pts, 128))
    keeps, records, truth = {}, {}, {}
    for k in range(n_photos):
        centre = np.array([-9.0 + 18.0 * k / max(n_photos - 1, 1), -30.0 + 2.0 * (k % 2), 1.6 + 0.5 * k])
        pose = look_at_cam_from_world(centre, np.array([0.0, 0.0, 6.0]))
        f = 750.0 + 60.0 * k
        cam = pose.transform(xyz)
        uv = f * cam[:, :2] / cam[:, 2:] + [W / 2, H / 2]
        vis = np.flatnonzero(
            (cam[:, 2] > 0) & (uv[:, 0] > 5) & (uv[:, 0] < W - 5) & (uv[:, 1] > 5) & (uv[:, 1] < H - 5)
        )
        vis = vis[rng.random(len(vis)) < 0.8]
        kp = uv[vis] + rng.normal(0, 0.5, (len(vis), 2))
        desc = base[vis] + rng.normal(0, 0.15, (len(vis), 128))
        clutter = 80
        kp = np.r_[kp, rng.uniform([0, 0], [W, H], (clutter, 2))]
        desc = np.r_[desc, rng.normal(0, 1, (clutter, 128))]
        desc = np.clip(np.abs(desc) * 40, 0, 255).astype(np.uint8)
        on_street = np.flatnonzero(street[vis])
        correct = rng.choice(on_street, n_correct, replace=False)
        pid = vis[correct]
        if k == shifted_photo:  # repetitive structure: each match points at the model point 4 m to the right
            target = xyz[pid] + [4.0, 0.0, 0.0]
            pid = street_ids[np.argmin(np.linalg.norm(xyz[street_ids][None] - target[:, None], axis=2), axis=1)]
        if random_pids:
            pid = rng.choice(street_ids, n_correct)
        q = np.r_[correct, rng.choice(len(kp), n_wrong, replace=False)]
        pid = np.r_[pid, rng.choice(street_ids, n_wrong)]
        photo = f"h{k}"
        keeps[photo] = {"kp": kp, "desc": desc, "q": q, "pid": pid}
        records[photo] = Registration(width=W, height=H, feature_scale=1.0, num_matches=len(q), status="failed")
        truth[photo] = (pose, f)
    return keeps, records, street_xyz, truth


def _errors(rec, truth):
    pose, _ = truth
    est = rec.pose()
    return float(rotation_angle_deg(est.rotation, pose.rotation)), float(np.linalg.norm(est.centre - pose.centre))


def test_attached_submodel_recovers_similarity_and_poses(tmp_path):
    keeps, records, street_xyz, truth = _scene()
    cfg = RegisterConfig()
    out, report = register_jointly(keeps, records, street_xyz, cfg, metric=True, ground_z=0.0, tmp=tmp_path)
    assert report["sub_models"][0]["attached"], report
    assert sorted(out) == sorted(keeps)
    for photo, rec in out.items():
        assert rec.status == "registered", (photo, rec.failure_reason)
        rot, centre = _errors(rec, truth[photo])
        assert rot < 0.5 and centre < 0.5, (photo, rot, centre)
        assert centre < 3 * rec.centre_std_m + 0.05  # the joint σ is not overconfident
        # the calibrated σ: the covariance and the spread of the re-adjustments on resampled cross-temporal
        # observations, inflated as for a photo registered alone; the rule judges it
        boot = rec.sigma_terms["bootstrap"]
        assert boot["centre_m"] > 0 and boot["rotation_deg"] > 0
        # the joint inflation (fitted on the demo's joint poses) on top of the photo-by-photo one
        k = cfg.uncertainty.centre_inflation * cfg.joint.centre_inflation
        assert rec.model_sigma_center_m == pytest.approx(k * max(rec.centre_std_m, boot["centre_m"]))
        k = cfg.uncertainty.rotation_inflation * cfg.joint.rotation_inflation
        assert rec.model_sigma_rotation_deg == pytest.approx(k * max(rec.rotation_std_deg, boot["rotation_deg"]))
        assert rec.sigma_terms["joint_inflation"] == {"centre": 1.4, "rotation": 1.9}
        assert centre < 2 * rec.model_sigma_center_m + 0.05
        assert abs(rec.focal_px - truth[photo][1]) / truth[photo][1] < 0.02
        assert rec.centre_std_m < 1.0 and rec.joint["cross_temporal_photo"] >= 10
        assert rec.joint["sub_model_photos"] == 5 and rec.joint["cross_temporal_sub_model"] >= 50
    # the similarity alone (before the adjustment) already maps the sub-model's cameras onto the true ones
    sub = reconstruct_submodels(keeps, {p: (W, H) for p in keeps}, _matches(keeps, cfg), cfg, tmp_path / "again")[0]
    from histscene.geometry import Sim3

    sim = Sim3.from_dict(report["sub_models"][0]["similarity"])
    for image in sub.images.values():
        centre = sim.apply(pose_from_rigid3d(image.cam_from_world()).centre[None])[0]
        assert np.linalg.norm(centre - truth[image.name][0].centre) < 1.0
    # combined with photo-by-photo records that found nothing: the joint poses fill in, provenance kept
    combined, taken = combine(records, out, cfg.joint)
    assert sorted(taken) == sorted(keeps)
    assert combined["h0"].alone_attempt["status"] == "failed"


def _matches(keeps, cfg):
    from histscene.build.joint_pairs import match_historic

    return match_historic(keeps, cfg)[0]


def test_submodel_with_one_wrong_photo_refuses_that_photo(tmp_path):
    # photo h2's cross-temporal matches all point 4 m off (repeated structure): consistent, so a PnP alone would
    # take them, but they disagree with the pose its historic matches give it
    keeps, records, street_xyz, truth = _scene(6, n_correct=15, shifted_photo=2)
    keeps["h2"]["q"], keeps["h2"]["pid"] = keeps["h2"]["q"][:15], keeps["h2"]["pid"][:15]
    cfg = RegisterConfig()
    out, report = register_jointly(keeps, records, street_xyz, cfg, metric=True, ground_z=0.0, tmp=tmp_path)
    assert report["sub_models"][0]["attached"], report
    assert out["h2"].status == "refused"
    assert "joint adjustment" in out["h2"].failure_reason and out["h2"].qvec_wxyz is None
    assert "h2" in report["sub_models"][0]["refused_photos"]
    for photo in set(keeps) - {"h2"}:
        assert out[photo].status == "registered", (photo, out[photo].failure_reason)
        rot, centre = _errors(out[photo], truth[photo])
        assert rot < 0.3 and centre < 0.3
    # a photo registered alone keeps its own record; the refusal is noted
    records["h2"] = Registration.from_json(records["h2"].to_json() | {"status": "registered"})
    combined, taken = combine(records, out, cfg.joint)
    assert "h2" not in taken and combined["h2"].status == "registered"
    assert combined["h2"].joint["status"] == "refused"


def test_unsupported_submodel_attaches_nothing(tmp_path):
    keeps, records, street_xyz, _ = _scene(n_correct=15, random_pids=True)
    cfg = RegisterConfig()
    out, report = register_jointly(keeps, records, street_xyz, cfg, metric=True, ground_z=0.0, tmp=tmp_path)
    sub = report["sub_models"][0]
    assert not sub["attached"] and "not supported" in sub["reason"] or "agree" in sub["reason"]
    assert all(r.status != "registered" and r.qvec_wxyz is None for r in out.values())
    combined, taken = combine(records, out, cfg.joint)
    assert taken == [] and all(r.status == "failed" for r in combined.values())


def test_fewer_than_two_matching_photos_is_a_clear_record(tmp_path):
    keeps, records, street_xyz, _ = _scene(3)
    rng = np.random.default_rng(1)
    for k in keeps.values():  # unrelated photos: nothing matches between them
        k["desc"] = rng.integers(0, 255, k["desc"].shape).astype(np.uint8)
    out, report = register_jointly(
        keeps, records, street_xyz, RegisterConfig(), metric=True, ground_z=0.0, tmp=tmp_path
    )
    assert out == {} and report["sub_models"] == []
    assert report["photos_matched"] == 0 and "no sub-model" in report["reason"]


def test_attach_without_cross_temporal_pairs(tmp_path):
    keeps, records, street_xyz, _ = _scene(3)
    for k in keeps.values():
        k["q"], k["pid"] = k["q"][:0], k["pid"][:0]
    cfg = RegisterConfig()
    sub = reconstruct_submodels(keeps, {p: (W, H) for p in keeps}, _matches(keeps, cfg), cfg, tmp_path)[0]
    out, report = attach(sub, keeps, records, street_xyz, cfg, metric=True, ground_z=0.0)
    assert out == {} and not report["attached"] and "only 0 cross-temporal 3-D pairs" in report["reason"]


@pytest.mark.parametrize("combine_mode", ["fill", "fill+better"])
def test_combine_modes(combine_mode):
    from histscene.config import JointConfig

    alone = Registration(width=W, height=H, status="registered", centre_std_m=0.8, rotation_std_deg=0.5)
    joint = Registration(width=W, height=H, status="registered", centre_std_m=0.2, rotation_std_deg=0.1, joint={})
    combined, taken = combine({"a": alone}, {"a": joint}, JointConfig(combine=combine_mode))
    assert taken == ([] if combine_mode == "fill" else ["a"])
    assert combined["a"].centre_std_m == (0.8 if combine_mode == "fill" else 0.2)


def test_candidate_pairs_vote_for_overlapping_photos():
    from histscene.build.joint_pairs import candidate_pairs

    keeps, _, _, _ = _scene(5)
    rng = np.random.default_rng(2)
    for extra in ("x0", "x1"):  # photos of something else: random descriptors
        keeps[extra] = {"kp": rng.uniform(0, W, (600, 2)), "desc": rng.integers(0, 255, (600, 128)).astype(np.uint8)}
    ids = sorted(keeps)
    pairs = candidate_pairs(keeps, ids, 2)
    facade = [i for i in ids if i.startswith("h")]
    for photo in facade:  # each facade photo's two best partners are facade photos
        assert sum(1 for p in pairs if photo in p and set(p) <= set(facade)) >= 2, (photo, pairs)
    assert len(pairs) <= 2 * len(ids) < len(ids) * (len(ids) - 1) // 2
    assert len(candidate_pairs(keeps, ids, 0)) == len(ids) * (len(ids) - 1) // 2


def test_cross_temporal_correspondences_join_direct_and_guided_inliers():
    from histscene.build.joint import cross_temporal

    keep = {"q": np.array([3, 1, 3]), "pid": np.array([30, 10, 30]), "inlier_q": np.array([1, 7]),
            "inlier_pid": np.array([10, 70])}  # fmt: skip
    q, pid = cross_temporal(keep)
    assert sorted(zip(q.tolist(), pid.tolist(), strict=True)) == [(1, 10), (3, 30), (7, 70)]
    assert len(cross_temporal({"kp": np.zeros((0, 2))})[0]) == 0


def test_byte_identical_duplicate_is_left_out(tmp_path):
    keeps, records, street_xyz, _ = _scene(4)
    keeps["h3"] = {k: v.copy() for k, v in keeps["h0"].items()}  # the same scan twice
    cfg = RegisterConfig()
    out, report = register_jointly(
        keeps, records, street_xyz, cfg, metric=True, ground_z=0.0, tmp=tmp_path, duplicates={"h3": "h0"}
    )
    assert report["duplicates_left_out"] == {"h3": "h0"} and "h3" not in out
    assert "h3" not in report["sub_models"][0]["photos"]
    combined, _ = combine(records, out, cfg.joint)
    assert combined["h3"].status == "failed" and combined["h3"].qvec_wxyz is None


def test_joint_bootstrap_spread_follows_the_cross_temporal_noise(tmp_path):
    """The joint bootstrap sees the noise of what ties a sub-model to the model: more noise on the cross-temporal
    keypoints, a wider spread; without samples the σ is the raw covariance and only the exact tier can take it."""
    import dataclasses

    spreads = []
    for noise in (0.3, 2.0):
        keeps, records, street_xyz, truth = _scene()
        rng = np.random.default_rng(1)
        for keep in keeps.values():  # noise on the keypoints of the cross-temporal correspondences only
            keep["kp"] = keep["kp"].copy()
            keep["kp"][keep["q"][:15]] += rng.normal(0, noise, (15, 2))
        out, report = register_jointly(
            keeps, records, street_xyz, RegisterConfig(), metric=True, ground_z=0.0, tmp=tmp_path / f"n{noise}"
        )
        assert report["sub_models"][0]["attached"], report
        spreads.append(np.median([r.sigma_terms["bootstrap"]["centre_m"] for r in out.values()]))
    assert spreads[1] > 2 * spreads[0]
    keeps, records, street_xyz, truth = _scene()
    cfg = RegisterConfig()
    cfg = dataclasses.replace(cfg, joint=dataclasses.replace(cfg.joint, bootstrap_samples=0))
    out, _ = register_jointly(keeps, records, street_xyz, cfg, metric=True, ground_z=0.0, tmp=tmp_path / "raw")
    for rec in out.values():
        assert rec.model_sigma_center_m is None and "bootstrap" not in (rec.sigma_terms or {})
        assert rec.status != "registered" or rec.tier == "exact"


def test_the_same_scan_at_another_size_is_left_out(tmp_path):
    """A photo that is another's scan at half the size (its keypoints scaled, the same descriptors) is found
    among the matched pairs and left out of the sub-model; it keeps its own record, the others attach."""
    keeps, records, street_xyz, truth = _scene(5)
    half = {k: v.copy() for k, v in keeps["h1"].items()}
    half["kp"] = half["kp"] * 0.5 + np.random.default_rng(4).normal(0, 0.2, half["kp"].shape)
    keeps["h5"] = half
    records["h5"] = Registration(width=W // 2, height=H // 2, feature_scale=1.0, num_matches=40, status="failed")
    cfg = RegisterConfig()
    out, report = register_jointly(keeps, records, street_xyz, cfg, metric=True, ground_z=0.0, tmp=tmp_path)
    assert report["same_scan_left_out"] == {"h5": "h1"}
    assert "h5" not in out and "h5" not in report["sub_models"][0]["photos"]
    assert report["sub_models"][0]["attached"] and out["h1"].status == "registered"


def test_a_photos_own_record_does_not_depend_on_the_joint_settings():
    """The per-photo records' settings key reads all of [build.register] but its joint table."""
    import dataclasses

    from histscene.build.register import per_photo_digest
    from histscene.config import get_scene_config

    scene = get_scene_config("demo")

    def with_register(**changes):
        reg = dataclasses.replace(scene.build.register, **changes)
        return dataclasses.replace(scene, build=dataclasses.replace(scene.build, register=reg))

    joint = dataclasses.replace(scene.build.register.joint, enabled=True, centre_inflation=3.0)
    assert per_photo_digest(with_register(joint=joint)) == per_photo_digest(scene)
    assert per_photo_digest(with_register(ratio_test=0.7)) != per_photo_digest(scene)


def test_joint_inflation_must_be_positive():
    from histscene.config import ConfigError, JointConfig

    with pytest.raises(ConfigError, match="build.register.joint.rotation_inflation"):
        JointConfig(rotation_inflation=0.0)
