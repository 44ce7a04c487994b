"""What limits a built real scene: the panoramas its SIFT model leaves out, and how precise its archival poses can be.

Usage (scene folders after ``reconstruct``, ``align`` and ``register``: one built with the defaults, one with
``--features aliked-lightglue``; either may be left out)::

    python benchmark/bench_limits.py --tag montbenon --sift /tmp/a/montbenon --learned /tmp/b/montbenon

1. **Panoramas left out of the SIFT model.** For each panorama none of whose frames the SIFT model holds: its
   distance to the nearest panorama in the model (GPS, metres), and the most verified matches any of its frames
   has with a frame of another panorama, in the SIFT database and in the learned one. On the learned database's
   best such pair, SIFT is run again as the register stage extracts it (≤ 1600 px, 8192 features, RootSIFT),
   plain, after CLAHE and with domain-size pooling, and matched with mutual nearest neighbours, ratio 0.8, then a
   fundamental-matrix MAGSAC at 4 px: the verified matches of each.
2. **Archival poses against the model's precision** (learned build). The model's own reprojection RMSE per
   observation, in pixels and in milliradians (pixels / focal length); for every archival pose PnP found with
   ≥ 30 inliers, refused or not: its inliers' RMSE in milliradians (photo pixels / the pose's focal length), its
   distance to the scene (median depth of the model points that project inside the photo, metres), its
   camera-centre σ (metres) and σ / distance. A photo fitted at
   the model's own angular noise cannot be made more precise by its matching.

Writes ``benchmark/results/limits_<tag>.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sqlite3
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from histscene.build.ingest import read_manifest
from histscene.build.matching import mutual_ratio_matches
from histscene.build.rigs import pano_groups
from histscene.build.sift import extract_sift, preprocess
from histscene.config import RegisterConfig, load_config
from histscene.geometry import Pose, geodetic_to_enu
from histscene.io import load_model
from histscene.layout import SceneLayout, write_json

RESULTS = Path(__file__).parent / "results"


def best_cross_pairs(database: Path, groups: dict[str, str], members: set[str]) -> tuple[int, tuple[str, str] | None]:
    """The most verified matches between a frame of ``members`` and a frame of another panorama."""
    if not database.exists():
        return 0, None
    con = sqlite3.connect(f"file:{database}?mode=ro", uri=True)
    try:
        names = dict(con.execute("SELECT image_id, name FROM images"))
        best, pair = 0, None
        for pair_id, rows in con.execute("SELECT pair_id, rows FROM two_view_geometries WHERE rows > 0"):
            a, b = (names[i] for i in pycolmap.pair_id_to_image_pair(pair_id))
            if (a in members) == (b in members) or groups.get(a) == groups.get(b):
                continue
            if rows > best:
                best, pair = int(rows), ((a, b) if a in members else (b, a))
        return best, pair
    finally:
        con.close()


def sift_verified(layout: SceneLayout, a: str, b: str, cfg: RegisterConfig, variant: str) -> int:
    """Verified SIFT matches of frames ``a`` and ``b`` (paths in the scene folder) under one variant."""
    feats = []
    for name in (a, b):
        grey = cv2.imread(str(layout.dir / name), cv2.IMREAD_GRAYSCALE)
        if grey is None:
            raise FileNotFoundError(f"{layout.dir / name}: not a readable image")
        mode = "clahe" if variant == "clahe" else "none"
        grey = preprocess(grey, dataclasses.replace(cfg, preprocess=mode))
        extra = {"domain_size_pooling": True} if variant == "dsp" else {}
        feats.append(extract_sift(grey, max_image_size=1600, max_num_features=8192, **extra))
    (k1, d1), (k2, d2) = feats
    m = mutual_ratio_matches(d1, d2, 0.8)
    if len(m) < 8:
        return 0
    _, mask = cv2.findFundamentalMat(
        k1[m[:, 0]].astype(np.float32), k2[m[:, 1]].astype(np.float32), cv2.USAC_MAGSAC, 4.0, 0.9999, 10000
    )
    return 0 if mask is None else int(mask.sum())


def left_out_panoramas(sift_dir: Path, learned_dir: Path | None) -> list[dict]:
    layout = SceneLayout(sift_dir)
    cfg = load_config(layout.config)
    manifest = read_manifest(layout, "contemporary")
    groups = pano_groups(manifest)
    model = load_model(layout, frame="model")
    in_model = {im.name for im in model.images.values() if im.has_pose}
    origin = (cfg.origin.lat, cfg.origin.lon, cfg.origin.alt)
    xy = {
        row.path: geodetic_to_enu(row.lat, row.lon, 0.0, origin)[:2]
        for row in manifest.itertuples()
        if np.isfinite(row.lat) and np.isfinite(row.lon)
    }
    kept = {groups[n] for n in in_model}
    out = []
    for group in sorted(set(groups.values()) - kept):
        members = {p for p, g in groups.items() if g == group}
        centre = np.mean([xy[p] for p in members if p in xy], axis=0)
        others = [np.linalg.norm(xy[p] - centre) for p in in_model if p in xy]
        n_sift, pair_sift = best_cross_pairs(layout.database, groups, members)
        row = {
            "panorama": group,
            "frames": len(members),
            "frames_listed": sorted(Path(p).name for p in members),
            "nearest_model_frame_m": round(float(min(others)), 1) if others else None,
            "sift_database_best_verified": n_sift,
            "sift_database_best_pair": pair_sift,
        }
        if learned_dir is not None:
            n_learned, pair = best_cross_pairs(SceneLayout(learned_dir).learned_database, groups, members)
            row["learned_database_best_verified"] = n_learned
            row["learned_database_best_pair"] = pair
            if pair is not None:
                row["sift_on_that_pair"] = {
                    v: sift_verified(layout, pair[0], pair[1], cfg.build.register, v) for v in ("plain", "clahe", "dsp")
                }
        out.append(row)
        print(json.dumps(row))
    return out


def model_angular_rmse(model: pycolmap.Reconstruction) -> dict:
    """RMS reprojection error over every observation of the model, px and mrad (px / the camera's focal)."""
    px, mrad = [], []
    for image in model.images.values():
        if not image.has_pose:
            continue
        cam = model.cameras[image.camera_id]
        pose = image.cam_from_world()
        f = float(cam.mean_focal_length())
        for p2 in image.points2D:
            if not p2.has_point3D():
                continue
            uv = cam.img_from_cam(pose * model.points3D[p2.point3D_id].xyz)
            e = float(np.linalg.norm(np.asarray(uv).ravel()[:2] - np.asarray(p2.xy)))
            px.append(e)
            mrad.append(1000.0 * e / f)
    return {
        "observations": len(px),
        "rmse_px": round(float(np.sqrt(np.mean(np.square(px)))), 3),
        "rmse_mrad": round(float(np.sqrt(np.mean(np.square(mrad)))), 3),
    }


def archival_precision(learned_dir: Path, min_inliers: int = 30) -> dict:
    layout = SceneLayout(learned_dir)
    model = load_model(layout)
    xyz = np.array([p.xyz for p in model.points3D.values()])
    rows = []
    for path in sorted(layout.registration_work.glob("*.json")):
        rec = json.loads(path.read_text())
        if rec.get("qvec_wxyz") is None or (rec.get("num_pose_inliers") or 0) < min_inliers:
            continue
        pose = Pose.from_qt(rec["qvec_wxyz"], rec["tvec"])
        f, cx, cy = rec["params"]
        cam = pose.transform(xyz)
        front = cam[:, 2] > 0
        uv = f * cam[front, :2] / cam[front, 2:3] + [cx, cy]
        seen = (uv[:, 0] >= 0) & (uv[:, 0] < rec["width"]) & (uv[:, 1] >= 0) & (uv[:, 1] < rec["height"])
        if not seen.any():
            continue
        distance = float(np.median(cam[front][seen, 2]))
        rows.append(
            {
                "photo": path.stem,
                "status": rec["status"],
                "pose_inliers": rec["num_pose_inliers"],
                "rmse_px": round(rec["reproj_rmse_px"], 2),
                "focal_px": round(rec["focal_px"], 1),
                "rmse_mrad": round(1000.0 * rec["reproj_rmse_px"] / rec["focal_px"], 2),
                "distance_m": round(distance, 1),
                "centre_std_m": round(rec["centre_std_m"], 2),
                "centre_std_over_distance": round(rec["centre_std_m"] / distance, 4),
            }
        )
    summary = {}
    if rows:
        for key in ("rmse_mrad", "distance_m", "centre_std_m", "centre_std_over_distance"):
            v = np.array([r[key] for r in rows], float)
            summary[key] = {"median": round(float(np.median(v)), 4), "min": float(v.min()), "max": float(v.max())}
    out = {
        "model": model_angular_rmse(model),
        "poses_with_min_inliers": len(rows),
        "min_inliers": min_inliers,
        "summary": summary,
        "photos": rows,
    }
    print(json.dumps({k: out[k] for k in ("model", "poses_with_min_inliers", "summary")}))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tag", required=True)
    ap.add_argument("--sift", type=Path, help="scene folder built with the defaults (SIFT)")
    ap.add_argument("--learned", type=Path, help="scene folder built with --features aliked-lightglue")
    args = ap.parse_args()
    result: dict = {"sift_build": args.sift and str(args.sift), "learned_build": args.learned and str(args.learned)}
    if args.sift is not None:
        result["panoramas_left_out_of_the_sift_model"] = left_out_panoramas(args.sift, args.learned)
    if args.learned is not None:
        result["archival_precision_learned"] = archival_precision(args.learned)
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / f"limits_{args.tag}.json"
    write_json(out, result)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
