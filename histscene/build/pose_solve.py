"""One historic photo's pose from 2-D/3-D correspondences: PnP-RANSAC with the focal length unknown, guided
matching, refinement of (pose, f, cx, cy), and the acceptance rule; the per-photo record they fill in.

A pose is accepted only if it passes every documented check (``RegisterConfig``): enough PnP inliers, inlier
ratio, inlier reprojection RMSE, a plausible focal length, strong enough perspective, the camera not below
ground nor absurdly high, its view direction not pointing at the sky, and its calibrated σ within the model
(uncertainty.py) within the coarse bounds; its tier is ``exact`` within the exact σ bounds, else ``coarse``.
A failure stays a failure: its pose columns are NaN.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from histscene.build.refine import pnp_unknown_focal, refine_pose_intrinsics
from histscene.build.uncertainty import calibrated_sigma
from histscene.config import RegisterConfig
from histscene.geometry import Pose, Sim3


@dataclass(kw_only=True)
class Registration:
    """The register stage's record of one historic photo (``registration/work/<image id>.json``).

    A field left at None is absent from the JSON file. Poses are cam_from_world in the model's frame (ENU metres
    when the alignment is metric), quaternion (w, x, y, z).
    """

    width: int  # photo width, px
    height: int  # photo height, px
    status: str = "failed"  # registered | refused (by the acceptance rule) | failed
    failure_reason: str | None = None  # why a photo is not registered (None when it is)
    features: str | None = None  # sift | aliked-lightglue: the features the record's pose was sought with
    feature_scale: float | None = None  # photo px per px of the copy its features were detected in
    num_features: int | None = None  # features detected in the photo
    num_matches: int | None = None  # matches after the ratio test (SIFT) or verified matches (learned)
    retrieved_frames: int | None = None  # retrieval: contemporary frames matched pairwise
    verified_frames: int | None = None  # retrieval: frames whose matches passed the fundamental-matrix check
    matched_frames: int | None = None  # learned: frames matched by LightGlue (retrieved and covisible)
    num_lifted: int | None = None  # learned: keypoints given a 3-D point
    lifted_by: dict | None = None  # learned: how many by model tracks and by triangulation
    num_correspondences: int | None = None  # 2-D/3-D correspondences given to PnP
    guided_rounds: list[dict] | None = None  # per round of guided matching: projected, candidates, inliers
    qvec_wxyz: list[float] | None = None  # cam_from_world rotation, quaternion (w, x, y, z)
    tvec: list[float] | None = None  # cam_from_world translation, model units (metres when metric)
    camera_model: str | None = None  # COLMAP camera model of ``params``
    params: list[float] | None = None  # SIMPLE_PINHOLE (f, cx, cy), px
    focal_px: float | None = None  # focal length, px
    intrinsics_origin: str | None = None  # where the intrinsics come from (pnp)
    num_inliers: int | None = None  # PnP inliers among the direct correspondences (before guided matching)
    inlier_ratio: float | None = None  # num_inliers / num_correspondences (direct)
    num_pose_inliers: int | None = None  # PnP inliers of the final pose (after guided matching)
    reproj_rmse_px: float | None = None  # RMSE of the final inliers' reprojection, photo px
    centre_std_m: float | None = None  # camera-centre standard deviation from the refinement, model units
    rotation_std_deg: float | None = None  # rotation standard deviation from the refinement, degrees
    focal_std_px: float | None = None  # focal-length standard deviation from the refinement, px
    sigma_center_m: float | None = None  # calibrated camera-centre σ of the ENU pose (uncertainty.py), m
    sigma_rotation_deg: float | None = None  # calibrated rotation σ of the ENU pose (uncertainty.py), degrees
    model_sigma_center_m: float | None = None  # calibrated centre σ within the model (no alignment term), m
    model_sigma_rotation_deg: float | None = None  # calibrated rotation σ within the model, degrees
    sigma_terms: dict | None = None  # the spreads the calibrated σ combines: covariance, bootstrap, alignment
    tier: str | None = None  # exact | coarse: which σ bounds of the acceptance rule a registered pose meets
    depth_spread: float | None = None  # (p90 - p10) / median of the inliers' depths
    distance_m: float | None = None  # median inlier depth along the optical axis, model units
    extract_seconds: float | None = None  # feature extraction time, s
    seconds: float | None = None  # time the photo took, s
    sift_attempt: dict | None = None  # sift+aliked-lightglue: status, failure_reason, num_inliers of SIFT first
    direct_correspondences: int | None = None  # propagation: the photo's own 2-D/3-D correspondences
    via: dict[str, int] | None = None  # propagation: registered photo -> tracks it carried over
    direct_inliers: int | None = None  # propagation: own correspondences that agree with the propagated pose
    propagation_failure: str | None = None  # propagation: why the photo stayed unregistered through others
    joint: dict | None = None  # joint registration: the photo's sub-model, counts, σ and status there
    alone_attempt: dict | None = None  # a joint pose: what the photo-by-photo registration had found
    provenance: dict | None = None  # method, how it was reached (direct | through historic | jointly), pose frame
    settings: str | None = None  # the config and alignment the record was made with (reuse key)

    def to_json(self) -> dict[str, Any]:
        """The JSON object of the record; fields at None are left out."""
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}

    @classmethod
    def from_json(cls, data: dict[str, Any], where: str = "record") -> Registration:
        """A record from its JSON object; ValueError naming ``where`` and the key for an unknown key."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{where}: unknown registration field(s) {unknown}")
        if "width" not in data or "height" not in data:
            raise ValueError(f"{where}: a registration record needs width and height")
        return cls(**data)

    def pose(self) -> Pose:
        """The record's cam_from_world pose (only for a record with a pose)."""
        return Pose.from_qt(self.qvec_wxyz, self.tvec)


def _or(value, default):
    """``value``, or ``default`` where the record leaves it unset (None)."""
    return default if value is None else value


def reprojection(pose: Pose, f: float, cx: float, cy: float, pts3d: np.ndarray, pts2d: np.ndarray) -> np.ndarray:
    """Pinhole reprojection error (px) of each correspondence; points behind the camera get +inf."""
    cam = pose.transform(pts3d)
    z = cam[:, 2]
    uv = f * cam[:, :2] / np.where(z > 1e-9, z, 1.0)[:, None] + [cx, cy]
    err = np.linalg.norm(uv - pts2d, axis=1)
    return np.where(z > 1e-9, err, np.inf)


def feature_scale(width: int, height: int, detected_side: int) -> float:
    """Photo pixels per pixel of the downscaled copy its features were detected in (long side ``detected_side``)."""
    return max(1.0, max(width, height) / detected_side)


def acceptance(result: Registration, cfg: RegisterConfig, *, metric: bool, ground_z: float) -> list[str]:
    """The reasons a PnP result is refused (empty: accepted).

    The RMSE bound is in the pixels the features were detected in (``result.feature_scale`` photo pixels
    each), so that a scan stored at a higher resolution than the detector uses is judged like the same scan
    stored at that resolution.
    """
    reasons = []
    r, rule = result, cfg.acceptance
    if r.num_inliers < rule.min_inliers:
        reasons.append(f"{r.num_inliers} inliers < {rule.min_inliers}")
    if r.inlier_ratio < rule.min_inlier_ratio:
        reasons.append(f"inlier ratio {r.inlier_ratio:.2f} < {rule.min_inlier_ratio}")
    scale = _or(r.feature_scale, 1.0)
    if r.reproj_rmse_px / scale > rule.max_rmse_px:
        at = f" ({r.reproj_rmse_px / scale:.2f} px at the features' scale, 1/{scale:.2f})" if scale > 1 else ""
        reasons.append(f"reprojection RMSE {r.reproj_rmse_px:.2f} px{at} > {rule.max_rmse_px}")
    rel_f = r.focal_px / max(r.width, r.height)
    if not rule.min_focal_ratio <= rel_f <= rule.max_focal_ratio:
        reasons.append(f"focal length {r.focal_px:.0f} px is {rel_f:.2f}× the image size")
    pose = r.pose()
    if _or(r.depth_spread, np.inf) < rule.min_depth_spread:
        reasons.append(
            f"weak perspective: the inliers' depths span {100 * r.depth_spread:.1f} % of their distance "
            f"(< {100 * rule.min_depth_spread:.0f} %), so focal length and distance cannot be told apart"
        )
    centre_sigma, rotation_sigma = pose_sigma(r)
    bound_r, bound_c, which = coarse_bounds(r, cfg)
    if _or(rotation_sigma, 0) > bound_r:
        reasons.append(f"rotation uncertain (σ {rotation_sigma:.2f}° > {bound_r}°, {which})")
    if metric and _or(centre_sigma, 0) > bound_c:
        d = _or(r.distance_m, np.nan)
        of = f", {100 * centre_sigma / d:.1f} % of its {d:.0f} m distance" if d > 0 else ""
        reasons.append(f"camera centre uncertain (σ {centre_sigma:.2f} m{of} > {bound_c} m, {which})")
    if metric:
        height = pose.centre[2] - ground_z
        if not rule.min_height_m <= height <= rule.max_height_m:
            reasons.append(f"camera {height:.1f} m above the ground (allowed {rule.min_height_m}…{rule.max_height_m})")
        elevation = np.degrees(np.arcsin(np.clip(pose.optical_axis[2], -1, 1)))
        if elevation > rule.max_elevation_deg:
            reasons.append(f"looks {elevation:.0f}° above the horizon")
    return reasons


def coarse_bounds(r: Registration, cfg: RegisterConfig) -> tuple[float, float, str]:
    """(rotation σ bound °, centre σ bound m, which tier's bounds they are): the widest σ a pose may have.

    The coarse tier's, unless the pose's inliers span less depth than ``coarse_min_depth_spread`` (the learned
    path's rule): there the exact tier's bounds are the only ones (docs/REGISTRATION.md, "Calibrated σ and tiers").
    """
    rule = cfg.acceptance
    spread = _or(r.depth_spread, np.inf)
    if spread >= rule.coarse_min_depth_spread:
        exact_only = (rule.coarse_max_rotation_std_deg, rule.coarse_max_centre_std_m) == (
            rule.max_rotation_std_deg, rule.max_centre_std_m,
        )  # fmt: skip
        which = "the exact tier's bound, the only tier for this pose" if exact_only else "the coarse tier's bound"
        return rule.coarse_max_rotation_std_deg, rule.coarse_max_centre_std_m, which
    which = (
        f"the exact tier's bound: the coarse tier needs the inliers' depths to span ≥ "
        f"{100 * rule.coarse_min_depth_spread:.0f} % of their distance, these span {100 * spread:.1f} %"
    )
    return rule.max_rotation_std_deg, rule.max_centre_std_m, which


def pose_sigma(r: Registration) -> tuple[float | None, float | None]:
    """(centre σ, rotation σ) the rule judges: the calibrated σ within the model (the registration's own, without
    the GPS alignment's), or the refinement's where none was made."""
    return _or(r.model_sigma_center_m, r.centre_std_m), _or(r.model_sigma_rotation_deg, r.rotation_std_deg)


def exact_tier_only(cfg: RegisterConfig) -> RegisterConfig:
    """``cfg`` whose coarse σ bounds are the exact tier's: the rule for poses whose σ is not calibrated."""
    a = cfg.acceptance
    return dataclasses.replace(
        cfg,
        acceptance=dataclasses.replace(
            a, coarse_max_centre_std_m=a.max_centre_std_m, coarse_max_rotation_std_deg=a.max_rotation_std_deg
        ),
    )


def tier(result: Registration, cfg: RegisterConfig, *, metric: bool) -> str:
    """``exact`` when the pose's σ (:func:`pose_sigma`) is within the exact bounds, else ``coarse``.

    For a pose that :func:`acceptance` accepts (so within the coarse bounds); a σ not known (None, NaN)
    does not count against the pose, as in the rule. The centre σ counts only in metric scenes.
    """
    rule = cfg.acceptance
    centre, rotation = pose_sigma(result)
    rotation_ok = not _or(rotation, 0) > rule.max_rotation_std_deg
    centre_ok = not metric or not _or(centre, 0) > rule.max_centre_std_m
    return "exact" if rotation_ok and centre_ok else "coarse"


def pnp(pts2d: np.ndarray, pts3d: np.ndarray, w: int, h: int, cfg: RegisterConfig):
    """PnP-RANSAC with unknown focal (pp at the centre): (pose, focal px, inlier mask (K,)) or None."""
    return pnp_unknown_focal(
        pts2d, pts3d, w, h, focal_px=1.2 * max(w, h), max_error_px=12.0 if cfg.naive else cfg.max_error_px,
        seed=0, max_trials=10000,
    )  # fmt: skip


def guided_rounds(
    kp: np.ndarray,
    desc: np.ndarray,
    q: np.ndarray,
    pids: np.ndarray,
    solution: tuple,
    index,
    cfg: RegisterConfig,
    w: int,
    h: int,
) -> tuple[np.ndarray, np.ndarray, tuple, list[dict]]:
    """Rounds of guided matching around a PnP solution; each round is kept only if it adds PnP inliers.

    The new correspondences are the guided matches plus the previous inliers (one feature per point and one
    point per feature). Returns the correspondences, the solution and the per-round stats.
    """
    rounds = []
    for _ in range(cfg.guided.rounds):
        pose, focal, mask = solution
        gq, gp, st = index.guided_match(
            kp, desc, pose, (focal, w / 2.0, h / 2.0), (w, h),
            radius_px=cfg.guided.radius_px, ratio=cfg.guided.ratio, max_distance=cfg.guided.max_distance,
        )  # fmt: skip
        cq, cp = np.r_[q[mask], gq], np.r_[pids[mask], gp]
        _, first = np.unique(cp, return_index=True)
        cq, cp = cq[np.sort(first)], cp[np.sort(first)]
        _, first = np.unique(cq, return_index=True)
        cq, cp = cq[np.sort(first)], cp[np.sort(first)]
        st["correspondences"] = int(len(cq))
        new = pnp(kp[cq], np.array([index.xyz[p] for p in cp]), w, h, cfg) if len(cq) >= 6 else None
        st["inliers"] = int(new[2].sum()) if new is not None else 0
        rounds.append(st)
        if new is None or new[2].sum() <= mask.sum():
            break
        q, pids, solution = cq, cp, new
    return q, pids, solution, rounds


def solve_pose(
    rec: Registration,
    kp: np.ndarray,
    q: np.ndarray,
    pids: np.ndarray,
    index,
    cfg: RegisterConfig,
    *,
    metric: bool,
    ground_z: float,
    keep: dict | None = None,
    desc: np.ndarray | None = None,
    alignment: list[Sim3] | None = None,
) -> Registration:
    """PnP-RANSAC with unknown focal, guided matching, refinement of (pose, f, cx, cy), the acceptance rule.

    kp (N, 2) px and desc (N, 128) the photo's features (without ``desc`` no guided matching); q (K,) feature
    indices and pids (K,) point3D ids of the 2-D/3-D correspondences; ``index``: has ``xyz`` (point3D id -> (3,)
    position) and, for guided matching, ``guided_match`` (a PointIndex); ``rec`` is updated and returned. The
    inlier count and ratio the rule judges are those of the direct matches (before guided matching), so that
    guided matching cannot make a chance pose look supported. ``alignment``: the align stage's resampled
    transforms (uncertainty.read_alignment_deltas) for the calibrated σ's alignment term (None: none).
    """
    w, h = rec.width, rec.height
    q, pids = np.asarray(q, int), np.asarray(pids, int)
    rec.num_correspondences = len(q)
    if keep is not None:
        keep.update(q=q, pid=pids)
    if len(q) < 6:
        rec.failure_reason = f"only {len(q)} 2D-3D correspondences (need ≥ 6 for PnP)"
        return rec
    solution = pnp(kp[q], np.array([index.xyz[p] for p in pids]), w, h, cfg)
    if solution is None:
        rec.failure_reason = f"PnP-RANSAC found no pose from {len(q)} correspondences"
        return rec
    direct_inliers, direct_ratio = int(solution[2].sum()), float(solution[2].mean())
    if desc is not None and not cfg.naive and cfg.guided.rounds and direct_inliers >= cfg.guided.min_inliers:
        q, pids, solution, rounds = guided_rounds(kp, desc, q, pids, solution, index, cfg, w, h)
        rec.guided_rounds = rounds
    pose, focal, mask = solution
    pts2d = kp[q]
    pts3d = np.array([index.xyz[p] for p in pids])
    if keep is not None:
        keep.update(inlier_q=q[mask], inlier_pid=pids[mask])
    cx, cy = w / 2.0, h / 2.0
    centre_std = rot_std = focal_std = float("nan")
    if mask.sum() >= 12:
        # the refinement's covariance feeds the acceptance rule in every mode (the naive pipeline is judged by
        # the same rule); its pose and intrinsics are used only when principal-point refinement is on
        ref = refine_pose_intrinsics(pts2d[mask], pts3d[mask], pose, focal, w, h, pp_prior_frac=cfg.pp_prior_frac)
        depth = np.median(pose.transform(pts3d[mask])[:, 2])
        before = np.median(reprojection(pose, focal, cx, cy, pts3d[mask], pts2d[mask]))
        # keep the refinement only when it converged to a nearby, better-fitting solution
        moved = np.linalg.norm(ref.pose.centre - pose.centre)
        converged = moved < 0.2 * depth and np.median(ref.residuals_px) <= before
        if cfg.refine_principal_point and not cfg.naive and converged:
            pose, focal, cx, cy = ref.pose, ref.focal_px, ref.cx, ref.cy
        centre_std, rot_std, focal_std = ref.centre_std_m, ref.rotation_std_deg, ref.focal_std_px
    if mask.sum() >= 12 and direct_inliers >= cfg.acceptance.min_inliers:
        # the calibrated σ (bootstrap re-solves: the costly part) only where the inlier count can pass the rule
        sigma = calibrated_sigma(
            pts2d[mask], pts3d[mask], pose, focal, w, h, cfg.uncertainty, covariance=(centre_std, rot_std),
            alignment=alignment if cfg.uncertainty.alignment and metric else None, pp_prior_frac=cfg.pp_prior_frac,
        )  # fmt: skip
        rec.sigma_center_m, rec.sigma_rotation_deg = sigma.centre_m, sigma.rotation_deg
        rec.model_sigma_center_m, rec.model_sigma_rotation_deg = sigma.model_centre_m, sigma.model_rotation_deg
        rec.sigma_terms = sigma.to_json()
    err = reprojection(pose, focal, cx, cy, pts3d[mask], pts2d[mask])
    depth = pose.transform(pts3d[mask])[:, 2]
    spread = float(np.subtract(*np.percentile(depth, [90, 10])) / np.median(depth)) if mask.sum() >= 6 else 0.0
    rec.qvec_wxyz = pose.qvec_wxyz.tolist()
    rec.tvec = pose.translation.tolist()
    rec.camera_model = "SIMPLE_PINHOLE"
    rec.params = [focal, cx, cy]
    rec.focal_px = focal
    rec.intrinsics_origin = "pnp"
    rec.num_inliers = direct_inliers
    rec.inlier_ratio = direct_ratio
    rec.num_pose_inliers = int(mask.sum())
    rec.reproj_rmse_px = float(np.sqrt((err**2).mean())) if len(err) else float("nan")
    rec.centre_std_m = centre_std
    rec.rotation_std_deg = rot_std
    rec.focal_std_px = focal_std
    rec.depth_spread = spread
    rec.distance_m = float(np.median(depth)) if len(depth) else float("nan")  # to the inliers, along the axis
    reasons = acceptance(rec, cfg, metric=metric, ground_z=ground_z)
    if reasons:
        rec.failure_reason = "refused by the acceptance rule: " + "; ".join(reasons)
        rec.status = "refused"
    else:
        rec.status = "registered"
        rec.tier = tier(rec, cfg, metric=metric)
    return rec
