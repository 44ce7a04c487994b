"""One historic photo registered against the contemporary model: by SIFT (:func:`register_image`) or by learned
features (:func:`register_learned`), the learned path's acceptance rule and the method description a record
carries. The stage that runs them over a scene is :mod:`histscene.build.register`.
"""

from __future__ import annotations

import dataclasses
import time
from types import SimpleNamespace

import numpy as np
import pycolmap

from histscene.build.point_index import PointIndex
from histscene.build.pose_solve import Registration, feature_scale, solve_pose
from histscene.build.sift import historic_features, sift_max_side
from histscene.config import RegisterConfig
from histscene.io import read_rgb


def register_image(
    grey: np.ndarray,
    index: PointIndex,
    cfg: RegisterConfig,
    *,
    metric: bool,
    ground_z: float,
    keep: dict | None = None,
    features: tuple[np.ndarray, np.ndarray] | None = None,
    size: tuple[int, int] | None = None,
    alignment: list | None = None,
) -> Registration:
    """Register one historic image; returns the per-image record (status, pose, intrinsics, counts).

    ``grey`` (H, W) uint8, or None when its ``features`` (kp, desc from :func:`historic_features`) and
    ``size`` (width, height) are given. ``keep``: filled with the photo's features (``kp`` (N, 2), ``desc``
    (N, 128)) and, when a pose was found, its PnP inlier correspondences (``inlier_q`` feature indices,
    ``inlier_pid`` point3D ids), for :func:`histscene.build.propagation.propagate`. ``alignment``: the align
    stage's resampled transforms, for the calibrated σ (:func:`histscene.build.pose_solve.solve_pose`).
    """
    if features is None:
        h, w = grey.shape
        kp, desc = historic_features(grey, cfg)
    else:
        (w, h), (kp, desc) = size, features
    ratio = 0.8 if cfg.naive else cfg.ratio_test
    rec = Registration(width=w, height=h, feature_scale=feature_scale(w, h, sift_max_side(cfg)), num_features=len(kp))
    if keep is not None:
        keep.update(kp=kp, desc=desc)
    if len(kp) == 0:
        rec.failure_reason = "no SIFT features (blank or featureless image)"
        return rec
    if cfg.matching == "retrieval" and not cfg.naive:
        frames = index.retrieve(desc, top_k=cfg.retrieval_top_k)
        q, pids, stats = index.match_frames(kp, desc, frames, cfg)
        rec.retrieved_frames = len(frames)
        rec.verified_frames = stats["frames_verified"]
    elif cfg.matching in ("global", "retrieval"):
        q, pids, stats = index.match(desc, ratio=ratio)
    else:
        raise ValueError(f"build.register.matching {cfg.matching!r} must be global or retrieval")
    rec.num_matches = stats["after_ratio"]
    return solve_pose(
        rec, kp, q, pids, index, cfg, metric=metric, ground_z=ground_z, keep=keep, desc=desc, alignment=alignment
    )


# build.register.features: SIFT, learned (ALIKED + LightGlue), or SIFT first and learned for what it leaves
FEATURES = ("sift", "aliked-lightglue", "sift+aliked-lightglue")


def register_learned(
    path,
    frames,
    matcher,
    cfg: RegisterConfig,
    *,
    metric: bool,
    ground_z: float,
    alignment: list | None = None,
    keep: dict | None = None,
) -> Registration:
    """Register one historic photo with learned features (histscene.build.learned); the record as for SIFT.

    ``keep``: filled with what joint registration needs of the photo: its ALIKED features (``kp``, ``desc``,
    ``size``), its triangulated points ``xyz`` and its correspondences into them (``q``/``pid``,
    ``inlier_q``/``inlier_pid``: indices into ``xyz``).
    """
    from histscene.build.learned import correspondences

    t0 = time.perf_counter()
    rgb = read_rgb(path)
    h, w = rgb.shape[:2]
    query = matcher.extract(rgb, cfg.learned.max_side)
    rec = Registration(
        width=w, height=h, num_features=len(query.kp), feature_scale=feature_scale(w, h, cfg.learned.max_side),
        extract_seconds=time.perf_counter() - t0,
    )  # fmt: skip
    if keep is not None:
        keep.update(kp=query.kp, desc=query.desc, size=np.array(query.size))
    if len(query.kp) == 0:
        rec.failure_reason = "no ALIKED keypoints (blank or featureless image)"
        return rec
    q, xyz, stats = correspondences(query, frames, matcher, cfg)
    if keep is not None:
        keep["xyz"] = xyz
    rec.retrieved_frames, rec.verified_frames = stats["retrieved_frames"], stats["verified_frames"]
    rec.matched_frames = stats["matched_frames"]
    rec.num_matches = stats["verified"]
    rec.num_lifted, rec.lifted_by = stats["lifted"], stats["lifted_by"]
    points = SimpleNamespace(xyz=dict(enumerate(xyz)))
    rule = learned_rule(cfg)
    return solve_pose(
        rec, query.kp, q, np.arange(len(q)), points, rule, metric=metric, ground_z=ground_z, alignment=alignment,
        keep=keep,
    )  # fmt: skip


def learned_rule(cfg: RegisterConfig) -> RegisterConfig:
    """The acceptance rule of a learned-feature pose: the RMSE bound of [build.register.learned], and the coarse tier
    only where the inliers span at least ``acceptance.learned_coarse_min_depth_spread`` of their distance.

    Below it the inlier bootstrap cannot see the focal length / distance trade-off that the points' shared error
    drives: on the demo, distant learned views 12 m and 16 m off stated a calibrated σ of 2.7 m and 4.4 m with
    depth spreads of 5 % and 3 %, while every learned pose spanning ≥ 49 % was within 1σ (docs/REGISTRATION.md).
    Joint registration's bound on a sub-model's cross-temporal RMSE (``joint.max_cross_rmse_px``, set for SIFT)
    is scaled by the same ratio as the per-photo RMSE bound (``learned.max_rmse_px / acceptance.max_rmse_px``).
    """
    a = cfg.acceptance
    # joint registration's support bound on the sub-model's cross-temporal RMSE scales with the per-photo one
    rmse_scale = cfg.learned.max_rmse_px / a.max_rmse_px
    return dataclasses.replace(
        cfg,
        acceptance=dataclasses.replace(
            cfg.acceptance, max_rmse_px=cfg.learned.max_rmse_px,
            coarse_min_depth_spread=max(a.coarse_min_depth_spread, a.learned_coarse_min_depth_spread),
        ),
        joint=dataclasses.replace(cfg.joint, max_cross_rmse_px=cfg.joint.max_cross_rmse_px * rmse_scale),
    )  # fmt: skip


def method_description(cfg: RegisterConfig, features: str | None = None) -> str:
    """How a record's pose was sought; ``features``: the path that produced it (default: the config's)."""
    if cfg.naive:
        return "naive SIFT + PnP"
    if (features or cfg.features) == "aliked-lightglue":
        return (
            f"ALIKED + LightGlue with {cfg.learned.top_k} retrieved frames, F-RANSAC, 3-D through the model's "
            "tracks or by triangulation (lifted_by) -> PnP-RANSAC + refinement"
        )
    match = {
        "global": "one index of all model observations",
        "retrieval": f"retrieval of {cfg.retrieval_top_k} frames, pairwise matching + F-RANSAC",
    }.get(cfg.matching, cfg.matching)
    guided = f" -> guided matching ({cfg.guided.radius_px:g} px)" if cfg.guided.rounds else ""
    return f"SIFT ({cfg.preprocess}) -> {match} -> PnP-RANSAC{guided} + refinement"


def ground_height(model: pycolmap.Reconstruction) -> float:
    """The scene's ground level (ENU z): a low percentile of the sparse points' heights."""
    z = np.array([p.xyz[2] for p in model.points3D.values()])
    return float(np.percentile(z, 2)) if len(z) else 0.0
