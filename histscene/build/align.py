"""Stage *align*: bring the SfM model into the scene's metric ENU frame with the contemporary GPS.

Method (``gravity``, default): street-level cameras are upright (no roll), so their x axes are horizontal and
the model's 'up' is the direction orthogonal to all of them. The model is first rotated so that up is +z; then
a robust (RANSAC) 2-D similarity (scale, heading, east/north shift) is fitted to the GPS positions, and the
height offset is fixed by the GPS altitude (``use_altitude``) or by the assumed camera height above the origin
(``camera_height_m``, since phone/car GPS altitude is often off by tens of metres). Method ``gps3d`` fits a
full 3-D Sim3 to (lat, lon, alt) instead.

Writes ``alignment.json`` (``enu_from_model``: x_enu = s R x_model + t; residuals in metres; inliers; the
quality gate; ``metric``; ``bootstrap``: the fit re-done on resampled GPS inliers, for the calibrated σ of the
registered poses) and the transformed model to ``sfm/model_enu``. A scene without enough GPS, or whose
alignment fails the gate, is marked non-metric: its model is copied unchanged and every later number is in
model units.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
from pathlib import Path

import numpy as np

from histscene.build.ingest import read_manifest
from histscene.build.uncertainty import bootstrap_alignment
from histscene.config import SceneConfig
from histscene.geometry import (
    Sim3,
    geodetic_to_enu,
    pose_from_rigid3d,
    ransac_sim3,
    rotation_between,
    sim3_to_pycolmap,
    up_from_cameras,
)
from histscene.io import load_model
from histscene.layout import SceneLayout, read_json, write_json

log = logging.getLogger("histscene.align")

ALIGN_BOOTSTRAP_SAMPLES = 64  # resamplings of the GPS fit for its own spread (alignment.json -> bootstrap)


def fit_gravity_sim3(
    centres_model: np.ndarray,
    rotations_model: np.ndarray,
    targets_enu: np.ndarray,
    *,
    threshold_m: float,
    fix_height: np.ndarray | None,
    seed: int = 0,
) -> tuple[Sim3, np.ndarray, dict]:
    """enu_from_model from upright cameras + horizontal GPS.

    centres_model (N, 3), rotations_model (N, 3, 3) cam_from_world in the model frame, targets_enu (N, 3).
    ``fix_height`` (N,) target ENU heights for the vertical offset (None: use targets_enu[:, 2]).
    Returns the Sim3, the inlier mask and diagnostics.
    """
    up, roll_rms = up_from_cameras(rotations_model)
    r_up = rotation_between(up, np.array([0.0, 0.0, 1.0]))
    levelled = centres_model @ r_up.T
    src = np.c_[levelled[:, :2], np.zeros(len(levelled))]
    dst = np.c_[targets_enu[:, :2], np.zeros(len(levelled))]
    planar, inliers = ransac_sim3(src, dst, inlier_threshold=threshold_m, seed=seed)
    # keep only the rotation about z (the planar fit cannot tilt, but guard against numerical flips)
    yaw = np.arctan2(planar.rotation[1, 0], planar.rotation[0, 0])
    r_yaw = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    s = planar.scale
    heights = targets_enu[:, 2] if fix_height is None else fix_height
    tz = float(np.median(heights[inliers] - s * levelled[inliers, 2]))
    t = np.array([planar.translation[0], planar.translation[1], tz])
    sim = Sim3(s, r_yaw @ r_up, t)
    return sim, inliers, {"camera_roll_rms": roll_rms, "model_up": up.tolist()}


def residuals(sim: Sim3, centres_model: np.ndarray, targets_enu: np.ndarray) -> dict:
    d = sim.apply(centres_model) - targets_enu
    horiz = np.linalg.norm(d[:, :2], axis=1)
    return {"horizontal_m": horiz, "vertical_m": d[:, 2]}


def run(*, scene: SceneConfig, layout: SceneLayout, overwrite: bool = False) -> dict:
    cfg = scene.build.align
    model = load_model(layout, frame="model")
    manifest = read_manifest(layout, "contemporary").set_index("path")
    origin = (scene.origin.lat, scene.origin.lon, scene.origin.alt)

    names, centres, rots, targets, alts = [], [], [], [], []
    for image in model.images.values():
        if not image.has_pose or image.name not in manifest.index:
            continue
        row = manifest.loc[image.name]
        if not (np.isfinite(row["lat"]) and np.isfinite(row["lon"])):
            continue
        pose = pose_from_rigid3d(image.cam_from_world())
        names.append(row["image_id"])
        centres.append(pose.centre)
        rots.append(pose.rotation)
        alt = row["alt"] if np.isfinite(row["alt"]) else np.nan
        alts.append(alt)
        targets.append(geodetic_to_enu(row["lat"], row["lon"], origin[2] if np.isnan(alt) else alt, origin))
    n_gps = len(names)
    report: dict = {
        "frame_from": "SfM model (arbitrary)",
        "frame_to": f"ENU about lat {origin[0]}°, lon {origin[1]}°, alt {origin[2]} m (metres)",
        "method": "gravity",
        "gps_images": n_gps,
        "registered_images": model.num_reg_images(),
    }
    metric = False
    sim = Sim3.identity()
    if n_gps < 3:
        report["reason"] = f"only {n_gps} registered image(s) have GPS (need ≥ 3): scene is non-metric"
        log.warning(f"align: {report['reason']}")
    else:
        centres_a = np.array(centres)
        targets_a = np.array(targets)
        alts_a = np.array(alts, float)
        if cfg.use_altitude and np.isfinite(alts_a).mean() > 0.5:
            fix = None
            report["height_from"] = "GPS altitude"
        else:
            fix = np.full(n_gps, cfg.camera_height_m)
            report["height_from"] = f"assumed camera height {cfg.camera_height_m} m above the origin"
        sim, inliers, diag = fit_gravity_sim3(
            centres_a, np.array(rots), targets_a, threshold_m=cfg.ransac_threshold_m, fix_height=fix
        )
        res = residuals(sim, centres_a, targets_a)
        h = res["horizontal_m"]
        report.update(diag)
        report.update(
            {
                "inliers": int(inliers.sum()),
                "residual_horizontal_m": {
                    "median": float(np.median(h)),
                    "mean": float(h.mean()),
                    "p90": float(np.percentile(h, 90)),
                    "rmse_inliers": float(np.sqrt((h[inliers] ** 2).mean())),
                },
                "per_image_residual_m": {n: round(float(v), 3) for n, v in zip(names, h, strict=True)},
                "scale_m_per_model_unit": sim.scale,
            }
        )
        gate = {
            "min_inliers": cfg.min_inliers,
            "max_median_residual_m": cfg.max_median_residual_m,
            "inliers_ok": int(inliers.sum()) >= cfg.min_inliers,
            "residual_ok": float(np.median(h[inliers])) <= cfg.max_median_residual_m,
        }
        metric = gate["inliers_ok"] and gate["residual_ok"]
        report["quality_gate"] = gate
        if metric:
            # the fit's own spread: re-fitted on resamplings of its GPS inliers (uncertainty.py, the calibrated σ)
            heights = targets_a[:, 2] if fix is None else fix
            deltas = bootstrap_alignment(
                centres_a[inliers], np.array(rots)[inliers], targets_a[inliers], heights[inliers], sim,
                samples=ALIGN_BOOTSTRAP_SAMPLES, seed=0,
            )  # fmt: skip
            report["bootstrap"] = {
                "what": "enu'_from_enu: the alignment re-fitted on GPS inliers resampled with replacement, "
                "composed with the inverse of enu_from_model",
                "samples": len(deltas),
                "seed": 0,
                "deltas": [d.to_dict() for d in deltas],
            }
        if not metric:
            report["reason"] = "alignment failed its quality gate: scene is non-metric (model units)"
            log.warning(f"align: {report['reason']} ({gate})")
            sim = Sim3.identity()
    report["metric"] = metric
    report["units"] = "m" if metric else "model units"
    report["enu_from_model"] = sim.to_dict()

    with tempfile.TemporaryDirectory(dir=layout.sfm_dir) as tmp:
        staged = Path(tmp) / "model_enu"
        staged.mkdir()
        if metric:
            model.transform(sim3_to_pycolmap(sim))
        model.write_binary(str(staged))
        if layout.enu_model_dir.exists():
            shutil.rmtree(layout.enu_model_dir)
        staged.rename(layout.enu_model_dir)
    write_json(layout.alignment, report)
    if metric:
        r = report["residual_horizontal_m"]
        log.info(
            f"align: {report['inliers']}/{n_gps} GPS positions agree; horizontal residual median {r['median']:.2f} m, "
            f"p90 {r['p90']:.2f} m; scale {sim.scale:.4f} m per model unit"
        )
    return {k: v for k, v in report.items() if k not in ("per_image_residual_m", "bootstrap")}


def read_alignment(layout: SceneLayout) -> dict:
    if not layout.alignment.exists():
        raise FileNotFoundError(f"{layout.alignment} is missing: run the align stage first")
    return read_json(layout.alignment)
