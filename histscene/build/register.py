"""Stage *register*: historic photographs into the contemporary model by SIFT and PnP-RANSAC.

For each historic image: contrast normalisation (CLAHE; grey, low-contrast scans lose most SIFT responses
without it) -> SIFT at a higher resolution and feature budget than the contemporary images -> matches to the
features of the contemporary images that observe model points (one FLANN index over all those observations;
a match's 3-D point comes through the model's tracks) with a ratio test against the nearest *other* 3-D point
-> ``pycolmap.estimate_and_refine_absolute_pose`` with the focal length unknown -> the acceptance rule.

A pose is accepted only if it passes every documented check (``RegisterConfig``): enough PnP inliers, inlier
ratio, inlier reprojection RMSE, a plausible focal length, the camera not below ground nor absurdly high, and
its view direction not pointing at the sky. A failure stays a failure: its pose columns are NaN.

Per-image results go to ``registration/work/<image id>.json`` as they finish, so an interrupted run resumes;
the table ``registration/historic.parquet`` is written at the end.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass

import cv2
import numpy as np
import pandas as pd
import pycolmap
from tqdm import tqdm

from histscene.build.align import read_alignment
from histscene.build.images import read_grey
from histscene.build.ingest import read_manifest
from histscene.build.reconstruct import load_model
from histscene.build.refine import refine_pose_intrinsics
from histscene.config import RegisterConfig, SceneConfig
from histscene.geometry import Pose
from histscene.layout import SceneLayout, read_json, write_json, write_parquet

log = logging.getLogger("histscene.register")

POSE_CONVENTION = "cam_from_world, OpenCV axes, quaternion (w, x, y, z)"


# --------------------------------------------------------------------------- preprocessing + features


def preprocess(grey: np.ndarray, cfg: RegisterConfig) -> np.ndarray:
    """Contrast normalisation of a greyscale uint8 image (H, W) as configured."""
    if cfg.preprocess == "none" or cfg.naive:
        return grey
    if cfg.preprocess == "clahe":
        tiles = max(2, int(round(max(grey.shape) / 128)))
        return cv2.createCLAHE(clipLimit=cfg.clahe_clip, tileGridSize=(tiles, tiles)).apply(grey)
    raise ValueError(f"build.register.preprocess {cfg.preprocess!r} must be none or clahe")


def extract_sift(grey: np.ndarray, *, max_image_size: int, max_num_features: int) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints (N, 2) in full-resolution pixel coordinates and uint8 RootSIFT descriptors (N, 128)."""
    h, w = grey.shape
    scale = 1.0
    if max(h, w) > max_image_size:
        scale = max(h, w) / max_image_size
        grey = cv2.resize(grey, (round(w / scale), round(h / scale)), interpolation=cv2.INTER_AREA)
    opts = pycolmap.FeatureExtractionOptions()
    opts.sift.max_num_features = max_num_features
    opts.num_threads = 1
    extractor = pycolmap.FeatureExtractor.create(opts)
    kp, desc = extractor.extract_from_uint8_array(np.ascontiguousarray(grey))
    kp = pycolmap.keypoints_to_matrix(kp)[:, :2].astype(np.float64) * scale
    return kp, np.asarray(desc.data, np.uint8)


# --------------------------------------------------------------------------- the 3-D descriptor index


@dataclass
class PointIndex:
    """Descriptors of every model observation, each labelled with its 3-D point."""

    descriptors: np.ndarray  # (M, 128) float32
    point_ids: np.ndarray  # (M,) int64 point3D id of each descriptor
    image_ids: np.ndarray  # (M,) int64 contemporary image of each descriptor
    xyz: dict[int, np.ndarray]  # point3D id -> (3,) position in the model's (ENU) frame
    matcher: cv2.FlannBasedMatcher

    @classmethod
    def build(cls, model: pycolmap.Reconstruction, database_path) -> PointIndex:
        db = pycolmap.Database.open(database_path)
        descs, pids, iids = [], [], []
        try:
            for image_id, image in model.images.items():
                if not image.has_pose:
                    continue
                d = np.asarray(db.read_descriptors(image_id).data, np.uint8)
                idx = np.array(image.get_observation_point2D_idxs(), dtype=np.int64)
                if len(idx) == 0:
                    continue
                descs.append(d[idx])
                pids.append(np.array([image.points2D[i].point3D_id for i in idx], dtype=np.int64))
                iids.append(np.full(len(idx), image_id, dtype=np.int64))
        finally:
            db.close()
        if not descs:
            raise ValueError("the model has no observed 3-D points to register against")
        descriptors = np.concatenate(descs).astype(np.float32)
        matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 96})
        matcher.add([descriptors])
        matcher.train()
        xyz = {pid: np.asarray(p.xyz, float) for pid, p in model.points3D.items()}
        return cls(descriptors, np.concatenate(pids), np.concatenate(iids), xyz, matcher)

    def match(self, desc: np.ndarray, *, ratio: float, k: int = 8) -> tuple[np.ndarray, np.ndarray, dict]:
        """2-D -> 3-D matches: (query feature indices (K,), point3D ids (K,), stats).

        Ratio test against the nearest neighbour that belongs to a *different* 3-D point (several
        observations of one point are not competitors); each 3-D point keeps its best 2-D match.
        """
        if len(desc) == 0:
            return np.zeros(0, int), np.zeros(0, int), {"raw": 0, "after_ratio": 0}
        knn = self.matcher.knnMatch(desc.astype(np.float32), k=k)
        q_idx, p_ids, dists = [], [], []
        for qi, neigh in enumerate(knn):
            if not neigh:
                continue
            best = neigh[0]
            pid = self.point_ids[best.trainIdx]
            second = next((m.distance for m in neigh[1:] if self.point_ids[m.trainIdx] != pid), None)
            if second is not None and best.distance > ratio * second:
                continue
            q_idx.append(qi)
            p_ids.append(pid)
            dists.append(best.distance)
        stats = {"raw": len(knn), "after_ratio": len(q_idx)}
        if not q_idx:
            return np.zeros(0, int), np.zeros(0, int), stats
        q_idx, p_ids, dists = np.array(q_idx), np.array(p_ids), np.array(dists)
        order = np.argsort(dists, kind="stable")
        _, first = np.unique(p_ids[order], return_index=True)
        keep = np.sort(order[first])
        return q_idx[keep], p_ids[keep], stats


# --------------------------------------------------------------------------- one image


def _reprojection(pose: Pose, f: float, cx: float, cy: float, pts3d: np.ndarray, pts2d: np.ndarray) -> np.ndarray:
    """Pinhole reprojection error (px) of each correspondence; points behind the camera get +inf."""
    cam = pose.transform(pts3d)
    z = cam[:, 2]
    uv = f * cam[:, :2] / np.where(z > 1e-9, z, 1.0)[:, None] + [cx, cy]
    err = np.linalg.norm(uv - pts2d, axis=1)
    return np.where(z > 1e-9, err, np.inf)


def acceptance(result: dict, cfg: RegisterConfig, *, metric: bool, ground_z: float) -> list[str]:
    """The reasons a PnP result is refused (empty: accepted)."""
    reasons = []
    if result["num_inliers"] < cfg.min_inliers:
        reasons.append(f"{result['num_inliers']} inliers < {cfg.min_inliers}")
    if result["inlier_ratio"] < cfg.min_inlier_ratio:
        reasons.append(f"inlier ratio {result['inlier_ratio']:.2f} < {cfg.min_inlier_ratio}")
    if result["reproj_rmse_px"] > cfg.max_rmse_px:
        reasons.append(f"reprojection RMSE {result['reproj_rmse_px']:.2f} px > {cfg.max_rmse_px}")
    rel_f = result["focal_px"] / max(result["width"], result["height"])
    if not 0.3 <= rel_f <= 10:
        reasons.append(f"focal length {result['focal_px']:.0f} px is {rel_f:.2f}× the image size")
    pose = Pose.from_qt(result["qvec_wxyz"], result["tvec"])
    if result.get("rotation_std_deg", 0) > cfg.max_rotation_std_deg:
        reasons.append(f"rotation uncertain (σ {result['rotation_std_deg']:.2f}° > {cfg.max_rotation_std_deg}°)")
    if metric and result.get("centre_std_m", 0) > cfg.max_centre_std_m:
        reasons.append(f"camera centre uncertain (σ {result['centre_std_m']:.2f} m > {cfg.max_centre_std_m} m)")
    if metric:
        height = pose.centre[2] - ground_z
        if not cfg.min_height_m <= height <= cfg.max_height_m:
            reasons.append(f"camera {height:.1f} m above the ground (allowed {cfg.min_height_m}…{cfg.max_height_m})")
        elevation = np.degrees(np.arcsin(np.clip(pose.optical_axis[2], -1, 1)))
        if elevation > 60:
            reasons.append(f"looks {elevation:.0f}° above the horizon")
    return reasons


def register_image(grey: np.ndarray, index: PointIndex, cfg: RegisterConfig, *, metric: bool, ground_z: float) -> dict:
    """Register one historic image; returns the per-image record (status, pose, intrinsics, counts)."""
    h, w = grey.shape
    max_size = 1024 if cfg.naive else cfg.max_image_size
    n_feat = 4096 if cfg.naive else cfg.max_num_features
    ratio = 0.8 if cfg.naive else cfg.ratio_test
    rec: dict = {"width": w, "height": h, "status": "failed"}
    kp, desc = extract_sift(preprocess(grey, cfg), max_image_size=max_size, max_num_features=n_feat)
    rec["num_features"] = len(kp)
    if len(kp) == 0:
        rec["failure_reason"] = "no SIFT features (blank or featureless image)"
        return rec
    q, pids, stats = index.match(desc, ratio=ratio)
    rec["num_matches"] = stats["after_ratio"]
    rec["num_correspondences"] = len(q)
    if len(q) < 6:
        rec["failure_reason"] = f"only {len(q)} 2D-3D correspondences (need ≥ 6 for PnP)"
        return rec
    pts2d = kp[q]
    pts3d = np.array([index.xyz[p] for p in pids])
    focal0 = 1.2 * max(w, h)
    camera = pycolmap.Camera.create_from_model_name(0, "SIMPLE_PINHOLE", focal0, w, h)
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.estimate_focal_length = True
    est.ransac.max_error = 12.0 if cfg.naive else cfg.max_error_px
    est.ransac.random_seed = 0
    est.ransac.max_num_trials = 10000
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = True
    out = pycolmap.estimate_and_refine_absolute_pose(pts2d, pts3d, camera, est, ref)
    if out is None:
        rec["failure_reason"] = f"PnP-RANSAC found no pose from {len(q)} correspondences"
        return rec
    mask = np.asarray(out["inlier_mask"], bool)
    pose = Pose(np.asarray(out["cam_from_world"].rotation.matrix()), np.asarray(out["cam_from_world"].translation))
    focal, cx, cy = float(camera.focal_length), w / 2.0, h / 2.0
    centre_std = rot_std = float("nan")
    if cfg.refine_principal_point and not cfg.naive and mask.sum() >= 12:
        ref = refine_pose_intrinsics(pts2d[mask], pts3d[mask], pose, focal, w, h, pp_prior_frac=cfg.pp_prior_frac)
        depth = np.median(pose.transform(pts3d[mask])[:, 2])
        before = np.median(_reprojection(pose, focal, cx, cy, pts3d[mask], pts2d[mask]))
        # keep the refinement only when it converged to a nearby, better-fitting solution
        if np.linalg.norm(ref.pose.centre - pose.centre) < 0.2 * depth and np.median(ref.residuals_px) <= before:
            pose, focal, cx, cy = ref.pose, ref.focal_px, ref.cx, ref.cy
        centre_std, rot_std = ref.centre_std_m, ref.rotation_std_deg
    err = _reprojection(pose, focal, cx, cy, pts3d[mask], pts2d[mask])
    rec.update(
        {
            "qvec_wxyz": pose.qvec_wxyz.tolist(),
            "tvec": pose.translation.tolist(),
            "camera_model": "SIMPLE_PINHOLE",
            "params": [focal, cx, cy],
            "focal_px": focal,
            "intrinsics_origin": "pnp",
            "num_inliers": int(mask.sum()),
            "inlier_ratio": float(mask.mean()),
            "reproj_rmse_px": float(np.sqrt((err**2).mean())) if len(err) else float("nan"),
            "centre_std_m": centre_std,
            "rotation_std_deg": rot_std,
        }
    )
    reasons = acceptance(rec, cfg, metric=metric, ground_z=ground_z)
    if reasons:
        rec["failure_reason"] = "refused by the acceptance rule: " + "; ".join(reasons)
        rec["status"] = "refused"
    else:
        rec["status"] = "registered"
    return rec


# --------------------------------------------------------------------------- stage


TABLE_COLUMNS = [
    "image_id", "status", "failure_reason", "qw", "qx", "qy", "qz", "tx", "ty", "tz", "frame", "camera_model",
    "width", "height", "params", "focal_px", "intrinsics_origin", "num_features", "num_matches",
    "num_correspondences", "num_inliers", "inlier_ratio", "reproj_rmse_px", "centre_std_m", "rotation_std_deg",
    "provenance", "seconds",
]  # fmt: skip


def to_row(image_id: str, rec: dict, frame: str) -> dict:
    """A registration-table row; a failed or refused image keeps NaN pose columns (no substitute pose)."""
    registered = rec["status"] == "registered"
    q = rec.get("qvec_wxyz") if registered else None
    t = rec.get("tvec") if registered else None
    row = {
        "image_id": image_id,
        "status": "registered" if registered else "failed",
        "failure_reason": rec.get("failure_reason"),
        "qw": q[0] if q else np.nan, "qx": q[1] if q else np.nan,
        "qy": q[2] if q else np.nan, "qz": q[3] if q else np.nan,
        "tx": t[0] if t else np.nan, "ty": t[1] if t else np.nan, "tz": t[2] if t else np.nan,
        "frame": frame,
        "camera_model": rec.get("camera_model") if registered else None,
        "width": rec["width"], "height": rec["height"],
        "params": json.dumps(rec.get("params")) if registered else None,
        "focal_px": rec.get("focal_px", np.nan) if registered else np.nan,
        "intrinsics_origin": rec.get("intrinsics_origin") if registered else None,
        "num_features": rec.get("num_features", 0),
        "num_matches": rec.get("num_matches", 0),
        "num_correspondences": rec.get("num_correspondences", 0),
        "num_inliers": rec.get("num_inliers", 0),
        "inlier_ratio": rec.get("inlier_ratio", np.nan),
        "reproj_rmse_px": rec.get("reproj_rmse_px", np.nan),
        "centre_std_m": rec.get("centre_std_m", np.nan),
        "rotation_std_deg": rec.get("rotation_std_deg", np.nan),
        "provenance": json.dumps(rec.get("provenance", {})),
        "seconds": rec.get("seconds", np.nan),
    }  # fmt: skip
    return row


def ground_height(model: pycolmap.Reconstruction) -> float:
    """The scene's ground level (ENU z): a low percentile of the sparse points' heights."""
    z = np.array([p.xyz[2] for p in model.points3D.values()])
    return float(np.percentile(z, 2)) if len(z) else 0.0


def run(*, scene: SceneConfig, layout: SceneLayout, overwrite: bool = False) -> dict:
    cfg = scene.build.register
    alignment = read_alignment(layout)
    metric = bool(alignment["metric"])
    frame = "enu" if metric else "model"
    model = load_model(layout, frame="enu")
    manifest = read_manifest(layout, "historic")
    work = layout.registration_work
    work.mkdir(parents=True, exist_ok=True)
    settings = json.dumps({"register": scene.digest("build", "register"), "model": alignment["enu_from_model"]})
    index = None
    ground_z = ground_height(model)
    records = {}
    for row in tqdm(list(manifest.itertuples()), desc="register historic", unit="img", disable=None):
        out = work / f"{row.image_id}.json"
        if out.exists() and not overwrite:
            try:
                prev = read_json(out)
                if prev.get("settings") == settings:
                    records[row.image_id] = prev
                    continue
            except ValueError:
                pass  # a damaged partial result is recomputed
        if index is None:
            t0 = time.perf_counter()
            index = PointIndex.build(model, layout.database)
            log.info(
                f"register: index of {len(index.descriptors)} observations built in {time.perf_counter() - t0:.1f} s"
            )
        t0 = time.perf_counter()
        path = layout.abs(row.path)
        if not path.exists():
            rec = {
                "status": "failed",
                "failure_reason": f"image file {path} is missing",
                "width": 0,
                "height": 0,
            }
        else:
            rec = register_image(read_grey(path), index, cfg, metric=metric, ground_z=ground_z)
        rec["seconds"] = time.perf_counter() - t0
        rec["provenance"] = {
            "method": "naive SIFT + PnP" if cfg.naive else "SIFT (CLAHE) -> model observations -> PnP-RANSAC",
            "reached": "direct" if rec["status"] == "registered" else None,
            "pose_frame": frame,
        }
        rec["settings"] = settings
        write_json(out, rec)
        records[row.image_id] = rec
        if rec["status"] != "registered":
            log.debug(f"register: {row.image_id}: {rec.get('failure_reason')}")

    table = pd.DataFrame([to_row(i, r, frame) for i, r in records.items()], columns=TABLE_COLUMNS)
    write_parquet(layout.registration, table)
    n_reg = int((table["status"] == "registered").sum())
    refused = sum(1 for r in records.values() if r["status"] == "refused")
    summary = {
        "historic": len(table),
        "registered": n_reg,
        "refused_by_acceptance_rule": refused,
        "failed": len(table) - n_reg - refused,
        "frame": frame,
        "pose_convention": POSE_CONVENTION,
        "naive": cfg.naive,
        "median_inliers": float(table.loc[table.status == "registered", "num_inliers"].median()) if n_reg else 0.0,
    }
    write_json(layout.registration_report, summary)
    log.info(f"register: {n_reg}/{len(table)} historic images registered ({refused} refused by the acceptance rule)")
    return summary


def read_registration(layout: SceneLayout) -> pd.DataFrame:
    if not layout.registration.exists():
        raise FileNotFoundError(f"{layout.registration} is missing: run the register stage first")
    return pd.read_parquet(layout.registration)
