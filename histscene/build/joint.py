"""Joint registration: the archival photos reconstructed among themselves, the sub-model attached in one step.

Archival photos of one building match each other far better than they match today's frames, and a set of them
shares one geometry. With ``[build.register.joint] enabled = true``, after the photo-by-photo registration:

1. **sub-models**: the candidate pairs of photos are matched (the SIFT path: the photos' SIFT features, mutual
   nearest neighbours, ratio test, fundamental-matrix RANSAC; the learned path: their ALIKED features, LightGlue,
   fundamental-matrix RANSAC), the verified matches go into
   a temporary COLMAP database (one SIMPLE_PINHOLE camera per photo, focal length unknown) and COLMAP's
   incremental mapper reconstructs one or several sub-models in their own frame and scale;
2. **similarity**: the cross-temporal 2-D/3-D correspondences every photo got from the per-photo matching
   (feature -> contemporary point: a model track on the SIFT path, a point triangulated from the frames' poses
   on the learned path) whose feature is on a sub-model track give 3-D pairs (sub-model point,
   model point), pooled over all photos of the sub-model; a RANSAC similarity (:func:`histscene.geometry.ransac_sim3`)
   maps the sub-model into the model;
3. **one adjustment** (:mod:`histscene.build.joint_bundle`): the photos' poses, focal lengths, principal points
   and the sub-model's points free, the model's points fixed; residuals are the historic tracks and the
   cross-temporal correspondences that agree with the current poses (reselected each round). A photo whose own
   direct correspondences do not agree with its joint pose (fewer than ``min_photo_agreeing``) is taken out and
   the adjustment repeated;
4. **support**: a sub-model attaches only with ≥ ``min_similarity_inliers`` 3-D pairs on the similarity and ≥
   ``min_cross_inliers`` cross-temporal observations within ``max_cross_rmse_px`` after the adjustment; else it
   attaches nothing (recorded);
5. each photo's pose, with its calibrated σ (the adjustment's marginal covariance, :func:`joint_pose_std`, and
   the spread of the poses re-adjusted on resampled cross-temporal observations, :func:`joint_bootstrap`,
   combined and inflated as for a photo registered alone), goes through the acceptance rule
   (:func:`histscene.build.pose_solve.acceptance`) and its tiers.

The joint records are combined with the photo-by-photo ones by :func:`combine`. Nothing here writes a pose for a
photo that the joint solution does not support: a refused or unattached photo keeps its own record.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

import numpy as np
import pycolmap

from histscene.build.joint_bundle import Adjusted, Observations, adjust
from histscene.build.joint_pairs import match_historic, same_scans
from histscene.build.pose_solve import Registration, acceptance, exact_tier_only, reprojection, tier
from histscene.build.refine import pose_std
from histscene.build.uncertainty import Spread, alignment_spread, rms_spread, sigma_of
from histscene.config import JointConfig, RegisterConfig, UncertaintyConfig
from histscene.geometry import Pose, pose_from_rigid3d, ransac_sim3

log = logging.getLogger("histscene.joint")

ROUNDS = 3  # adjustment rounds: cross-temporal observations reselected, disagreeing photos taken out


def joint_pose_std(
    covariance: np.ndarray, params: np.ndarray, start_rotation: np.ndarray
) -> tuple[float, float, float]:
    """(centre σ model units, rotation σ °, focal σ px) of one photo from the joint adjustment's covariance.

    The raw Gauss–Newton σ (the same quantity the photo-by-photo refinement reports); :func:`joint_bootstrap`
    and :func:`histscene.build.uncertainty.combine` make the calibrated σ from it.
    """
    return pose_std(covariance, params, start_rotation)


def joint_bootstrap(
    poses: list[Pose], fixed: Observations, readjust, *, samples: int, seed: int
) -> list[Spread | None]:
    """Per photo of an adjusted sub-model (``poses``: the solution), the spread of its pose re-adjusted on
    ``samples`` resamplings (with replacement) of the sub-model's cross-temporal observations ``fixed``, seeded;
    None where fewer than two samples converge (or ``samples`` < 2).

    The cross-temporal observations are what ties the sub-model to the model, so their resampling moves the
    whole attachment (the similarity's share of each photo's error, which no per-photo bootstrap can see); the
    historic tracks stay as they are (their noise is in the covariance). ``readjust(fixed)``: the same
    adjustment with other cross-temporal observations, started at the solution; its poses.
    """
    n_c, n = len(poses), len(fixed.cam)
    if samples < 2 or n < 6:
        return [None] * n_c
    rng = np.random.default_rng(seed)
    centres, rotations = [], []
    for _ in range(samples):
        idx = rng.integers(0, n, n)
        try:
            again = readjust(Observations(cam=fixed.cam[idx], point=np.asarray(fixed.point)[idx], uv=fixed.uv[idx]))
        except np.linalg.LinAlgError:
            continue
        c = np.stack([p.centre for p in again])
        if np.isfinite(c).all():
            centres.append(c)
            rotations.append(np.stack([p.rotation for p in again]))
    if len(centres) < 2:
        return [None] * n_c
    centres, rotations = np.stack(centres), np.stack(rotations)
    return [rms_spread(centres[:, k], rotations[:, k], poses[k].rotation) for k in range(n_c)]


def reconstruct_submodels(
    keeps: dict[str, dict], sizes: dict[str, tuple[int, int]], matches: dict, cfg: RegisterConfig, tmp: Path
) -> list[pycolmap.Reconstruction]:
    """COLMAP's incremental mapper on the historic matches: the sub-models (image names = photo ids), largest first."""
    photos = sorted({i for pair in matches for i in pair})
    tmp.mkdir(parents=True, exist_ok=True)
    db_path = tmp / "historic.db"
    db = pycolmap.Database.open(str(db_path))
    ids = {}
    try:
        with pycolmap.DatabaseTransaction(db):
            for photo in photos:
                w, h = sizes[photo]
                cam = pycolmap.Camera.create_from_model_name(0, "SIMPLE_PINHOLE", 1.2 * max(w, h), w, h)
                cam.has_prior_focal_length = False  # unknown: the mapper estimates it per photo
                cam_id = db.write_camera(cam)
                sensor = pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cam_id)
                rig = pycolmap.Rig()
                rig.add_ref_sensor(sensor)
                rig_id = db.write_rig(rig)
                image_id = db.write_image(pycolmap.Image(name=photo, camera_id=cam_id))
                frame = pycolmap.Frame()
                frame.rig_id = rig_id
                frame.add_data_id(pycolmap.data_t(sensor, image_id))
                db.write_frame(frame)
                db.write_keypoints(image_id, np.asarray(keeps[photo]["kp"], np.float32))
                ids[photo] = image_id
            for (a, b), m in matches.items():
                m = np.ascontiguousarray(m, dtype=np.uint32)
                db.write_matches(ids[a], ids[b], m)
                geom = pycolmap.TwoViewGeometry()
                geom.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
                geom.inlier_matches = m
                db.write_two_view_geometry(ids[a], ids[b], geom)
    finally:
        db.close()
    opts = pycolmap.IncrementalPipelineOptions()
    opts.random_seed = opts.mapper.random_seed = opts.triangulation.random_seed = 0
    opts.num_threads = 1  # deterministic
    opts.min_model_size = cfg.joint.min_model_photos
    opts.mapper.init_min_num_inliers = cfg.joint.mapper_init_min_inliers
    opts.mapper.init_min_tri_angle = cfg.joint.mapper_init_min_angle_deg
    out = tmp / "models"
    out.mkdir(exist_ok=True)
    models = pycolmap.incremental_mapping(str(db_path), str(tmp), str(out), options=opts)
    return sorted(models.values(), key=lambda r: (-r.num_reg_images(), -r.num_points3D()))


def _photo_record(old: Registration, keep: dict, guided: bool) -> Registration:
    return Registration(
        width=old.width, height=old.height, feature_scale=old.feature_scale, num_features=len(keep["kp"]),
        num_matches=old.num_matches, features=old.features or "sift",
        num_correspondences=len(cross_temporal(keep, guided)[0]),
    )  # fmt: skip


def cross_temporal(keep: dict, guided: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """A photo's cross-temporal 2-D/3-D correspondences from its per-photo registration: (features (K,), point3D
    ids (K,)), unique pairs.

    Its direct matches (``q``/``pid``) and, with ``guided``, where a pose was found, that pose's PnP inliers after
    guided matching (``inlier_q``/``inlier_pid``; those of a refused pose too: the joint adjustment keeps only the
    ones within ``max_error_px`` of the joint pose).
    """
    extra = ("inlier_q", "inlier_pid") if guided else ("-", "-")
    q = np.r_[np.asarray(keep.get("q", []), int), np.asarray(keep.get(extra[0], []), int)]
    pid = np.r_[np.asarray(keep.get("pid", []), int), np.asarray(keep.get(extra[1], []), int)]
    if len(q) == 0:
        return q, pid
    pairs = np.unique(np.c_[q, pid], axis=0)
    return pairs[:, 0], pairs[:, 1]


def _direct(keep: dict, street_xyz: dict[int, np.ndarray], guided: bool) -> tuple[np.ndarray, np.ndarray]:
    """A photo's cross-temporal correspondences as (uv (K, 2) px, model points (K, 3))."""
    q, pid = cross_temporal(keep, guided)
    if len(q) == 0:
        return np.zeros((0, 2)), np.zeros((0, 3))
    return np.asarray(keep["kp"], float)[q], np.stack([street_xyz[int(p)] for p in pid])


def attach(
    sub: pycolmap.Reconstruction,
    keeps: dict[str, dict],
    records: dict[str, Registration],
    street_xyz: dict[int, np.ndarray],
    cfg: RegisterConfig,
    *,
    metric: bool,
    ground_z: float,
    alignment: list | None = None,
) -> tuple[dict[str, Registration], dict]:
    """One sub-model attached to the model: (a joint record per photo of it, the sub-model's report).

    ``keeps``: per photo its features ``kp`` (N, 2) px and direct correspondences ``q`` (feature) / ``pid`` (model
    point3D id); ``street_xyz``: point3D id -> (3,) in the model's frame; ``alignment``: the align stage's
    resampled ENU transforms (the published σ's alignment term; None: none). A sub-model that is not supported
    gives no records.
    """
    jc = cfg.joint
    images = {im.name: im for im in sub.images.values() if im.has_pose}
    photos = sorted(images)
    report: dict = {"photos": photos, "points": sub.num_points3D(), "attached": False}
    # 3-D pairs (sub-model point, model point) through the photos' features on sub-model tracks
    pairs = set()
    for photo in photos:
        keep, image = keeps[photo], images[photo]
        for q, pid in zip(*cross_temporal(keep, jc.guided_inliers), strict=True):
            p2d = image.points2D[int(q)]
            if p2d.has_point3D():
                pairs.add((int(p2d.point3D_id), int(pid)))
    report["cross_temporal_3d_pairs"] = len(pairs)
    if len(pairs) < max(3, jc.min_similarity_inliers):
        report["reason"] = f"only {len(pairs)} cross-temporal 3-D pairs (need ≥ {jc.min_similarity_inliers})"
        return {}, report
    pairs = sorted(pairs)
    src = np.stack([sub.points3D[a].xyz for a, _ in pairs])
    dst = np.stack([street_xyz[b] for _, b in pairs])
    sim, _ = ransac_sim3(src, dst, inlier_threshold=jc.similarity_max_error_m, seed=0, min_inliers=3)
    n_sim = int((np.linalg.norm(sim.apply(src) - dst, axis=1) < jc.similarity_max_error_m).sum())
    report["similarity"] = sim.to_dict() | {"inliers": n_sim}
    if n_sim < jc.min_similarity_inliers:
        report["reason"] = (
            f"similarity not supported: {n_sim} of {len(pairs)} cross-temporal 3-D pairs within "
            f"{jc.similarity_max_error_m} m (need ≥ {jc.min_similarity_inliers})"
        )
        return {}, report

    # the sub-model in the model's frame: the adjustment's start
    point_ids = sorted(sub.points3D)
    point_index = {pid: i for i, pid in enumerate(point_ids)}
    points = sim.apply(np.stack([sub.points3D[p].xyz for p in point_ids]))
    poses = {p: sim.transform_pose(pose_from_rigid3d(images[p].cam_from_world())) for p in photos}
    intr = {p: np.array(images[p].camera.params[:3], float) for p in photos}
    track_obs = {}
    for p in photos:
        idx = np.array([i for i, p2d in enumerate(images[p].points2D) if p2d.has_point3D()], int)
        track_obs[p] = (
            np.array([point_index[images[p].points2D[i].point3D_id] for i in idx], int),
            np.array([images[p].points2D[i].xy for i in idx], float).reshape(-1, 2),
        )
    direct = {p: _direct(keeps[p], street_xyz, jc.guided_inliers) for p in photos}
    active, refused = list(photos), {}
    result = None
    for _round in range(ROUNDS):
        if len(active) < jc.min_model_photos:
            break
        result, free, fixed, readjust = _adjust_round(active, poses, intr, points, track_obs, direct, records, cfg)
        for c, p in enumerate(active):
            poses[p], intr[p] = result.poses[c], result.intrinsics[c]
        points = result.points
        agree = {p: _agreeing(direct[p], poses[p], intr[p], cfg.max_error_px) for p in active}
        bad = [p for p in active if agree[p] < jc.min_photo_agreeing]
        for p in bad:
            refused[p] = (
                f"refused by the joint adjustment: only {agree[p]} of its {len(direct[p][0])} cross-temporal 2D-3D "
                f"matches lie within {cfg.max_error_px} px of its joint pose (need ≥ {jc.min_photo_agreeing})"
            )
        active = [p for p in active if p not in bad]
        if not bad and _round >= 1:
            break
    report["refused_photos"] = refused
    if len(active) < jc.min_model_photos or result is None or len(result.poses) != len(active):
        report["reason"] = f"{len(active)} photos agree with the joint solution (need ≥ {jc.min_model_photos})"
        return _refusals(refused, records, keeps, jc.guided_inliers), report

    # support of the whole sub-model: cross-temporal observations agreeing after the adjustment
    tol = cfg.max_error_px
    cross_ok = result.fixed_error_px <= tol
    scale = np.array([records[active[c]].feature_scale or 1.0 for c in fixed.cam])
    n_cross = int(cross_ok.sum())
    rmse = float(np.sqrt(np.mean((result.fixed_error_px[cross_ok] / scale[cross_ok]) ** 2))) if n_cross else np.inf
    report.update(cross_temporal_observations=n_cross, cross_temporal_rmse_px=rmse, attached_photos=len(active))
    if n_cross < jc.min_cross_inliers or rmse > jc.max_cross_rmse_px:
        report["reason"] = (
            f"not supported: {n_cross} cross-temporal observations agree with the joint solution (need ≥ "
            f"{jc.min_cross_inliers}) at an RMSE of {rmse:.2f} px (at most {jc.max_cross_rmse_px})"
        )
        return _refusals(refused, records, keeps, jc.guided_inliers), report
    report["attached"] = True
    t0 = time.perf_counter()
    spreads = joint_bootstrap(result.poses, fixed, readjust, samples=jc.bootstrap_samples, seed=cfg.uncertainty.seed)
    report["bootstrap_seconds"] = time.perf_counter() - t0
    out = _refusals(refused, records, keeps, jc.guided_inliers)
    for c, p in enumerate(active):
        out[p] = _joint_record(c, p, result, free, fixed, records, keeps, cfg, metric=metric, ground_z=ground_z,
                               bootstrap=spreads[c], alignment=alignment)  # fmt: skip
        out[p].joint.update(sub_model_photos=len(active), cross_temporal_sub_model=n_cross, direct_agreeing=agree[p])
    return out, report


def _agreeing(direct: tuple[np.ndarray, np.ndarray], pose: Pose, intr: np.ndarray, tol: float) -> int:
    uv, xyz = direct
    if len(uv) == 0:
        return 0
    return int((reprojection(pose, *intr, xyz, uv) <= tol).sum())


def _adjust_round(active, poses, intr, points, track_obs, direct, records, cfg) -> tuple:
    """One joint adjustment of the ``active`` photos: (result, historic observations, cross-temporal observations,
    ``readjust(cross-temporal observations) -> poses``: the same adjustment again from the result, for the
    bootstrap). The cross-temporal observations: direct matches within ``max_error_px`` of the current poses; the
    historic ones: sub-model observations within it."""
    tol = cfg.max_error_px
    f_cam, f_pt, f_uv, x_cam, x_xyz, x_uv = [], [], [], [], [], []
    for c, p in enumerate(active):
        pt, uv = track_obs[p]
        if len(pt):
            ok = reprojection(poses[p], *intr[p], points[pt], uv) <= tol
            f_cam.append(np.full(ok.sum(), c))
            f_pt.append(pt[ok])
            f_uv.append(uv[ok])
        duv, dxyz = direct[p]
        if len(duv):
            ok = reprojection(poses[p], *intr[p], dxyz, duv) <= tol
            x_cam.append(np.full(ok.sum(), c))
            x_xyz.append(dxyz[ok])
            x_uv.append(duv[ok])
    f_cam, f_pt = np.concatenate(f_cam or [[]]).astype(int), np.concatenate(f_pt or [[]]).astype(int)
    f_uv = np.concatenate(f_uv or [np.zeros((0, 2))])
    x_cam = np.concatenate(x_cam or [[]]).astype(int)
    x_xyz, x_uv = np.concatenate(x_xyz or [np.zeros((0, 3))]), np.concatenate(x_uv or [np.zeros((0, 2))])
    # free points seen at least twice; the others stay where they are
    used, counts = np.unique(f_pt, return_counts=True)
    keep_pt = used[counts >= 2]
    remap = np.full(len(points), -1)
    remap[keep_pt] = np.arange(len(keep_pt))
    sel = remap[f_pt] >= 0
    free = Observations(cam=f_cam[sel], point=remap[f_pt[sel]], uv=f_uv[sel])
    fixed = Observations(cam=x_cam, point=x_xyz, uv=x_uv)
    sizes = np.array([[records[p].width, records[p].height] for p in active], float)
    args = {"pp_sigma_px": cfg.pp_prior_frac * sizes.max(1), "pp_centre": sizes / 2.0, "loss_px": cfg.joint.loss_px}
    result = adjust([poses[p] for p in active], np.stack([intr[p] for p in active]), points[keep_pt], free, fixed,
                    **args)  # fmt: skip

    def readjust(other: Observations) -> list[Pose]:
        return adjust(result.poses, result.intrinsics, result.points, free, other, max_iterations=15, **args).poses

    moved = points.copy()
    moved[keep_pt] = result.points
    free_all = Observations(cam=free.cam, point=keep_pt[free.point], uv=free.uv)
    result = Adjusted(**{**result.__dict__, "points": moved})
    return result, free_all, fixed, readjust


def _refusals(refused: dict[str, str], records, keeps, guided: bool) -> dict[str, Registration]:
    out = {}
    for p, reason in refused.items():
        rec = _photo_record(records[p], keeps[p], guided)
        rec.status, rec.failure_reason = "refused", reason
        rec.joint = {"status": "refused", "reason": reason}
        out[p] = rec
    return out


def joint_uncertainty(cfg: RegisterConfig) -> UncertaintyConfig:
    """The joint σ's settings: ``[build.register.uncertainty]`` with its inflations multiplied by the joint ones.

    The photo-by-photo inflations were fitted on photos registered alone; on the demo, with every photo on the
    learned path, the joint σ so made covered the exact tier's true errors (within the model, after the best-fit
    Sim3) in 2σ for 75 % (centre) and 80 % (rotation) of the accepted joint poses: the joint adjustment holds the
    model's points fixed and its poses inherit their errors together, which neither the covariance nor the
    bootstrap sees. ``joint.centre_inflation`` / ``rotation_inflation`` are the in-sample 90 % fit, rounded up
    (``benchmark/results/joint_demo_aliked-lightglue_no-joint-inflation.json``; docs/REGISTRATION.md §2.2)."""
    u, j = cfg.uncertainty, cfg.joint
    return dataclasses.replace(
        u, centre_inflation=u.centre_inflation * j.centre_inflation,
        rotation_inflation=u.rotation_inflation * j.rotation_inflation,
    )  # fmt: skip


def _joint_record(
    c, photo, result: Adjusted, free, fixed, records, keeps, cfg, *, metric, ground_z, bootstrap, alignment
) -> Registration:
    """The record of one photo of an attached sub-model: pose, intrinsics, σ and counts, then the acceptance rule.

    The calibrated σ as for a photo registered alone (:mod:`histscene.build.uncertainty`): inflation ×
    max(covariance, ``bootstrap``) within the model, with the alignment's spread added for the published pose.
    Without a bootstrap (``joint.bootstrap_samples`` < 2, or too few samples converged) the σ is the raw
    covariance, judged against the exact tier's bounds only."""
    rec = _photo_record(records[photo], keeps[photo], cfg.joint.guided_inliers)
    pose, (f, cx, cy) = result.poses[c], result.intrinsics[c]
    tol = cfg.max_error_px
    fm, xm = free.cam == c, fixed.cam == c
    f_ok = result.free_error_px[fm] <= tol
    x_ok = result.fixed_error_px[xm] <= tol
    errs = np.r_[result.free_error_px[fm][f_ok], result.fixed_error_px[xm][x_ok]]
    xyz = np.r_[result.points[free.point[fm][f_ok]], fixed.point[xm][x_ok]]
    depth = pose.transform(xyz)[:, 2] if len(xyz) else np.zeros(0)
    centre_std, rot_std, focal_std = joint_pose_std(result.covariance[c], result.params[c], result.start_rotations[c])
    n_direct = rec.num_correspondences or 0
    rec.qvec_wxyz, rec.tvec = pose.qvec_wxyz.tolist(), pose.translation.tolist()
    rec.camera_model, rec.params, rec.focal_px = "SIMPLE_PINHOLE", [float(f), float(cx), float(cy)], float(f)
    rec.intrinsics_origin = "joint adjustment"
    rec.num_inliers = rec.num_pose_inliers = len(errs)
    rec.inlier_ratio = len(errs) / max(n_direct + int(fm.sum()), 1)
    rec.reproj_rmse_px = float(np.sqrt(np.mean(errs**2))) if len(errs) else float("nan")
    rec.centre_std_m, rec.rotation_std_deg, rec.focal_std_px = centre_std, rot_std, focal_std
    if bootstrap is not None:
        cov = Spread(float(centre_std), float(rot_std))
        align = alignment_spread(pose, alignment or []) if cfg.uncertainty.alignment and metric else None
        sigma = sigma_of(cov, bootstrap, align, joint_uncertainty(cfg))
        rec.sigma_center_m, rec.sigma_rotation_deg = sigma.centre_m, sigma.rotation_deg
        rec.model_sigma_center_m, rec.model_sigma_rotation_deg = sigma.model_centre_m, sigma.model_rotation_deg
        rec.sigma_terms = sigma.to_json() | {
            "bootstrap_of": "joint adjustment, cross-temporal observations resampled",
            "joint_inflation": {"centre": cfg.joint.centre_inflation, "rotation": cfg.joint.rotation_inflation},
        }
    rec.depth_spread = (
        float(np.subtract(*np.percentile(depth, [90, 10])) / np.median(depth)) if len(depth) >= 6 else 0.0
    )
    rec.distance_m = float(np.median(depth)) if len(depth) else float("nan")
    rec.joint = {
        "cross_temporal_photo": int(x_ok.sum()),
        "historic_observations": int(f_ok.sum()),
    }
    # a raw covariance (no bootstrap) is not calibrated: judged against the exact tier's bounds only
    rule = cfg if bootstrap is not None else exact_tier_only(cfg)
    reasons = acceptance(rec, rule, metric=metric, ground_z=ground_z)
    rec.status = "refused" if reasons else "registered"
    rec.failure_reason = ("refused by the acceptance rule: " + "; ".join(reasons)) if reasons else None
    rec.tier = None if reasons else tier(rec, rule, metric=metric)
    rec.joint["status"] = rec.status
    return rec


def register_jointly(
    keeps: dict[str, dict],
    records: dict[str, Registration],
    street_xyz: dict[int, np.ndarray],
    cfg: RegisterConfig,
    *,
    metric: bool,
    ground_z: float,
    tmp: Path,
    duplicates: dict[str, str] | None = None,
    pair_match=None,
    alignment: list | None = None,
) -> tuple[dict[str, Registration], dict]:
    """Sub-models of the historic photos, each attached to the model: (joint records by photo id, report).

    ``keeps`` / ``records``: the photo-by-photo features, direct correspondences and records; only photos with
    both take part. ``duplicates``: photo id -> the byte-identical photo it duplicates; a duplicate is left out
    (it would add the same observations twice) and keeps its own record; so does a photo that is the same scan
    as another at another size (:func:`same_scans`, found among the matched pairs). ``pair_match``: how two photos are
    matched (:func:`match_historic`; default SIFT). The report says what was matched,
    reconstructed and attached, and why not.
    """
    t0 = time.perf_counter()
    duplicates = {d: p for d, p in (duplicates or {}).items() if d in keeps}
    keeps = {i: k for i, k in keeps.items() if i in records and len(k.get("kp", ())) and i not in duplicates}
    matches, n_candidates = match_historic(keeps, cfg, pair_match)
    repeats = same_scans(matches, keeps, {i: (records[i].width, records[i].height) for i in keeps})
    matches = {pair: m for pair, m in matches.items() if not set(pair) & set(repeats)}
    matched = sorted({i for pair in matches for i in pair})
    report: dict = {
        "photos_with_features": len(keeps),
        "duplicates_left_out": duplicates,
        "same_scan_left_out": repeats,
        "candidate_pairs": n_candidates,
        "matched_pairs": len(matches),
        "photos_matched": len(matched),
        "match_seconds": time.perf_counter() - t0,
        "sub_models": [],
    }
    if len(matched) < 2:
        report["reason"] = (
            f"no sub-model: {len(matched)} archival photos match another (need ≥ 2 with ≥ {cfg.joint.min_pair_inliers} "
            "verified matches)"
        )
        report["seconds"] = time.perf_counter() - t0
        return {}, report
    sizes = {i: (records[i].width, records[i].height) for i in matched}
    models = reconstruct_submodels(keeps, sizes, matches, cfg, tmp)
    if not models:
        report["reason"] = f"the mapper made no sub-model of ≥ {cfg.joint.min_model_photos} photos"
    out: dict[str, Registration] = {}
    for k, sub in enumerate(models):
        recs, sub_report = attach(
            sub, keeps, records, street_xyz, cfg, metric=metric, ground_z=ground_z, alignment=alignment
        )
        for rec in recs.values():
            rec.joint["sub_model"] = k
        out.update({p: r for p, r in recs.items() if p not in out})
        report["sub_models"].append(sub_report)
        log.info(
            f"register: historic sub-model {k} ({len(sub_report['photos'])} photos): "
            + ("attached" if sub_report["attached"] else f"not attached ({sub_report.get('reason')})")
        )
    report["seconds"] = time.perf_counter() - t0
    return out, report


def combine(
    records: dict[str, Registration], joint: dict[str, Registration], cfg: JointConfig
) -> tuple[dict[str, Registration], list[str]]:
    """The photo-by-photo records with the joint ones filled in: (combined records, the photos given a joint pose).

    A joint pose is taken only where it passed the acceptance rule and the photo's own record did not
    (``combine = "fill"``), or also where both did and the joint σ of centre and rotation are both smaller
    (``"fill+better"``). Every other photo keeps its own record, with the joint attempt noted in ``joint``.
    """
    out, taken = dict(records), []
    for photo, j in joint.items():
        alone = records[photo]
        better = (
            cfg.combine == "fill+better"
            and alone.status == "registered"
            and j.centre_std_m is not None
            and (alone.centre_std_m is None or j.centre_std_m < alone.centre_std_m)
            and (alone.rotation_std_deg is None or j.rotation_std_deg < alone.rotation_std_deg)
        )
        attempt = dict(j.joint or {}) | {
            "status": j.status, "failure_reason": j.failure_reason, "tier": j.tier, "centre_std_m": j.centre_std_m,
            "rotation_std_deg": j.rotation_std_deg, "model_sigma_center_m": j.model_sigma_center_m,
            "model_sigma_rotation_deg": j.model_sigma_rotation_deg, "sigma_center_m": j.sigma_center_m,
            "sigma_rotation_deg": j.sigma_rotation_deg, "depth_spread": j.depth_spread, "distance_m": j.distance_m,
            "qvec_wxyz": j.qvec_wxyz, "tvec": j.tvec,
        }  # fmt: skip
        if j.status == "registered" and (alone.status != "registered" or better):
            j.alone_attempt = {
                "status": alone.status, "failure_reason": alone.failure_reason, "num_inliers": alone.num_inliers,
                "centre_std_m": alone.centre_std_m, "rotation_std_deg": alone.rotation_std_deg,
            }  # fmt: skip
            j.joint = attempt
            out[photo] = j
            taken.append(photo)
        else:
            kept = Registration.from_json(alone.to_json())
            kept.joint = attempt
            out[photo] = kept
    return out, taken
