"""SIFT vs learned features (ALIKED + LightGlue) on built scene folders: model, registration, refusal reasons.

Usage (each DIR a scene folder after ``reconstruct``, ``align`` and ``register``; e.g. one built as usual and a
copy rebuilt with ``histscene build SCENE --root COPY --only reconstruct align register --overwrite --features
aliked-lightglue``; the weights from ``histscene weights``)::

    python benchmark/bench_learned.py --tag montbenon sift=/tmp/a/montbenon learned=/tmp/b/montbenon

Per scene: the model (registered frames, points, reprojection error, the learned matching's pairs and times),
the GPS alignment (inliers, horizontal residual in metres, ENU), and the register stage: registered / refused /
failed, the features that ran and how the matches were lifted to 3-D, median PnP inliers and RMSE of the
registered and of the refused poses, and how often each acceptance-rule reason refused a pose. On a scene with
exact truth (the demo) the audit's errors (ENU, degrees and metres) and false registrations are added. Writes
``benchmark/results/registration_learned_<tag>.json``.
"""

from __future__ import annotations

import argparse
import json
import re
from collections import Counter
from pathlib import Path

import numpy as np

from histscene.config import load_config
from histscene.geometry import Pose, rotation_angle_deg
from histscene.io import load_model
from histscene.layout import SceneLayout, read_json, write_json

RESULTS = Path(__file__).parent / "results"


def reasons(records: list[dict]) -> dict[str, int]:
    """How often each acceptance-rule reason appears among refused poses (numbers stripped)."""
    out: Counter = Counter()
    for r in records:
        text = r.get("failure_reason") or ""
        if not text.startswith("refused by the acceptance rule: "):
            continue
        for part in text.split(": ", 1)[1].split("; "):
            key = re.sub(r"[-\d.]+", "#", part.split(":")[0]).strip()
            out[key] += 1
    return dict(out.most_common())


def pose_summary(record: dict) -> dict:
    pose = Pose.from_qt(record["qvec_wxyz"], record["tvec"])
    return {
        "_pose": pose,  # for the comparison across builds; not written
        "centre": np.round(pose.centre, 2).tolist(),
        "optical_axis": np.round(pose.rotation[2], 4).tolist(),
        "focal_px": round(record["focal_px"], 1),
        "inliers": record["num_inliers"],
        "rmse_px": round(record["reproj_rmse_px"], 2),
    }


def frame_poses(layout: SceneLayout) -> dict[str, Pose]:
    """cam_from_world of every posed contemporary frame of the ENU model, by file name."""

    recon = load_model(layout)
    return {
        im.name.split("/")[-1]: Pose(
            np.asarray(im.cam_from_world().rotation.matrix()), np.asarray(im.cam_from_world().translation)
        )
        for im in recon.images.values()
        if im.has_pose
    }


def across_builds(results: dict, frames: dict[str, dict[str, Pose]]) -> dict:
    """Photos registered in more than one build: how far apart their two poses are, in two frames.

    ``enu``: centre distance (m) and rotation angle (deg) in the scenes' ENU frames, which include each model's
    own georeferencing. ``relative_to_frame``: the same, with each pose expressed in the camera frame of the
    contemporary frame nearest to the photo that both models hold (what the photo's pose says about the scene
    around it, independent of how each model sits on the GPS).
    """
    out = {}
    labels = list(results)
    for i, a in enumerate(labels):
        for b in labels[i + 1 :]:
            common = sorted(set(frames[a]) & set(frames[b]))
            for image in sorted(set(results[a]["registered_poses"]) & set(results[b]["registered_poses"])):
                pa, pb = (results[k]["registered_poses"][image]["_pose"] for k in (a, b))
                entry = {
                    "enu": {
                        "centre_distance_m": round(float(np.linalg.norm(pa.centre - pb.centre)), 2),
                        "rotation_deg": round(float(rotation_angle_deg(pa.rotation, pb.rotation)), 2),
                    }
                }
                if common:
                    f = min(common, key=lambda n: float(np.linalg.norm(frames[a][n].centre - pa.centre)))
                    fa, fb = frames[a][f], frames[b][f]
                    ca, cb = fa.transform(pa.centre[None])[0], fb.transform(pb.centre[None])[0]
                    ra, rb = fa.rotation @ pa.rotation.T, fb.rotation @ pb.rotation.T  # frame_from_photo
                    entry["relative_to_frame"] = {
                        "frame": f,
                        "centre_distance_m": round(float(np.linalg.norm(ca - cb)), 2),
                        "rotation_deg": round(float(rotation_angle_deg(ra, rb)), 2),
                    }
                out[f"{image} {a} vs {b}"] = entry
    return out


def model_geometry(layout: SceneLayout) -> dict:
    """Ground (2nd percentile of point heights) and camera heights, and the frames' optical-axis elevation."""

    recon = load_model(layout)
    z = np.array([p.xyz[2] for p in recon.points3D.values()])
    posed = [im for im in recon.images.values() if im.has_pose]
    centres = np.array([im.projection_center()[2] for im in posed])
    elevation = [
        float(np.degrees(np.arcsin(np.clip(np.asarray(im.cam_from_world().rotation.matrix())[2, 2], -1, 1))))
        for im in posed
    ]
    return {
        "ground_height_m": round(float(np.percentile(z, 2)), 2) if len(z) else None,
        "frame_height_median_m": round(float(np.median(centres)), 2) if len(centres) else None,
        "frame_elevation_deg": {
            "median": round(float(np.median(elevation)), 2),
            "p10": round(float(np.percentile(elevation, 10)), 2),
            "p90": round(float(np.percentile(elevation, 90)), 2),
        }
        if elevation
        else None,
    }


def pose_figures(records: list[dict]) -> dict:
    """Medians over PnP poses: inliers, inlier ratio, RMSE (px), centre / rotation σ, and the lens (focal length
    over the image's long side, and the horizontal field of view it implies, degrees)."""

    def med(key, fn=lambda r, v: v):
        vals = [fn(r, r[key]) for r in records if r.get(key) is not None and np.isfinite(r[key])]
        return round(float(np.median(vals)), 3) if vals else None

    return {
        "count": len(records),
        "inliers": med("num_inliers"),
        "inlier_ratio": med("inlier_ratio"),
        "rmse_px": med("reproj_rmse_px"),
        "centre_std_m": med("centre_std_m"),
        "rotation_std_deg": med("rotation_std_deg"),
        "focal_over_long_side": med("focal_px", lambda r, f: f / max(r["width"], r["height"])),
        "horizontal_fov_deg": med("focal_px", lambda r, f: float(np.degrees(2 * np.arctan(r["width"] / (2 * f))))),
        "centre_std_at_most_1m": sum(1 for r in records if (r.get("centre_std_m") or np.inf) <= 1.0),
    }


def pose_quantiles(records: list[dict], key: str) -> dict | None:
    """min / median / max of a record field over the records that have it (finite)."""
    vals = [r[key] for r in records if r.get(key) is not None and np.isfinite(r[key])]
    if not vals:
        return None
    return {"n": len(vals), "min": float(np.min(vals)), "median": float(np.median(vals)), "max": float(np.max(vals))}


def joint_summary(layout: SceneLayout) -> dict:
    """Joint registration (``registration/joint.json``) and the stage's combined table: the sub-models, the photos
    registered in all (by tier and how they were reached, with their overlays), and for every photo that both
    the joint adjustment and its own registration gave a calibrated σ, the two (within the model)."""
    import pandas as pd

    joint = read_json(layout.registration_joint)
    table = pd.read_parquet(layout.registration)
    reg = table[table.status == "registered"]
    reached = [json.loads(p).get("reached") for p in reg.provenance]
    both = {}
    for photo, j in sorted(joint.get("photos", {}).items()):
        alone = read_json(layout.registration_work / f"{photo}.json")
        if j.get("model_sigma_center_m") is not None and alone.get("model_sigma_center_m") is not None:
            both[photo] = {
                "centre_sigma_m_alone_vs_joint": [alone["model_sigma_center_m"], j["model_sigma_center_m"]],
                "rotation_sigma_deg_alone_vs_joint": [alone["model_sigma_rotation_deg"], j["model_sigma_rotation_deg"]],
                "status_alone_vs_joint": [alone["status"], j.get("status")],
                "joint_reason": j.get("failure_reason"),
            }
    return {
        "features": joint.get("features"),
        "seconds": joint.get("seconds"),
        "match_seconds": joint.get("match_seconds"),
        "candidate_pairs": joint.get("candidate_pairs"),
        "matched_pairs": joint.get("matched_pairs"),
        "photos_matched": joint.get("photos_matched"),
        "same_scan_left_out": joint.get("same_scan_left_out"),
        "duplicates_left_out": joint.get("duplicates_left_out"),
        "sub_models": [
            {
                k: m.get(k)
                for k in (
                    "photos",
                    "attached",
                    "reason",
                    "cross_temporal_observations",
                    "cross_temporal_rmse_px",
                    "attached_photos",
                    "refused_photos",
                    "bootstrap_seconds",
                )
            }
            for m in joint.get("sub_models", [])
        ],  # fmt: skip
        "registered_jointly": joint.get("registered_jointly"),
        "registered_in_all": len(reg),
        "registered_by_tier": dict(Counter(reg.tier.fillna("?"))),
        "registered_by_reached": dict(Counter(r or "?" for r in reached)),
        "registered_with_overlay": sum(1 for i in reg.image_id if any(layout.overlays_dir.glob(f"{i}_*.png"))),
        "sigma_alone_vs_joint": both,
    }


def summarise(scene_dir: Path) -> dict:
    layout = SceneLayout(scene_dir)
    recon = read_json(layout.reconstruct_report)
    align = read_json(layout.alignment)
    paths = sorted(layout.registration_work.glob("*.json"))
    records = [json.loads(p.read_text()) for p in paths]
    reg = [r for r in records if r["status"] == "registered"]
    ref = [r for r in records if r["status"] == "refused"]

    def med(rs, key):
        vals = [r[key] for r in rs if r.get(key) is not None and np.isfinite(r[key])]
        return float(np.median(vals)) if vals else None

    rc = load_config(layout.config).build.reconstruct if layout.config.exists() else None
    out = {
        "settings": None
        if rc is None
        else {
            "prior_sigma_m": rc.priors.sigma_m,
            "prior_sigma_up_m": rc.priors.sigma_up_m,
            "known_pose_refine_rotation": rc.known_poses.refine_rotation,
        },
        "model": {
            "features": recon.get("features", "sift"),
            "images": recon["images"],
            "registered": recon["registered"],
            "points3D": recon["points3D"],
            "mean_reprojection_error_px": recon["mean_reprojection_error_px"],
            "learned_matching": {k: v for k, v in (recon.get("learned_matching") or {}).items() if k != "weights"},
            "seconds": recon.get("seconds"),
            # known poses: how far the bundle adjustment moved the panorama centres from their GPS (ENU metres)
            "panorama_centres_from_gps_m": (recon.get("known_poses") or {})
            .get("centres_final", {})
            .get("displacement_from_gps_m"),
        },
        # what the model says about its own geometry: where its ground lies against its cameras (ENU metres), and
        # how far above the horizon its frames look (degrees; the rig rotations, REGISTRATION.md §1.1)
        "geometry_enu": model_geometry(layout),
        "alignment_enu": {
            "metric": align.get("metric"),
            "inliers": align.get("inliers"),
            "of": align.get("registered_images"),
            "residual_horizontal_m": align.get("residual_horizontal_m"),
        },
        "register": {
            "historic": len(records),
            "registered": len(reg),
            "refused": len(ref),
            "failed": len(records) - len(reg) - len(ref),
            "methods": dict(Counter(r.get("provenance", {}).get("method", "?") for r in records)),
            "lifted_by": dict(Counter(r.get("lifted_by", "SIFT tracks") for r in records)),
            "median_inliers_registered": med(reg, "num_inliers"),
            "median_inliers_refused": med(ref, "num_inliers"),
            "median_rmse_px_registered": med(reg, "reproj_rmse_px"),
            "median_rmse_px_refused": med(ref, "reproj_rmse_px"),
            # every pose PnP found (registered or refused): its support, precision and lens
            "poses_with_30_or_more_inliers": pose_figures([r for r in records if (r.get("num_inliers") or 0) >= 30]),
            "photos_with_30_or_more_inliers": sum(1 for r in records if (r.get("num_inliers") or 0) >= 30),
            "max_inliers": max((r.get("num_inliers") or 0 for r in records), default=0),
            "refusal_reasons": reasons(records),
            "seconds_per_photo_median": med(records, "seconds"),
            "registered_by_tier": dict(Counter(r.get("tier") or "?" for r in reg)),
            "depth_spread_registered": pose_quantiles(reg, "depth_spread"),
            "model_sigma_center_m_registered": pose_quantiles(reg, "model_sigma_center_m"),
            "model_sigma_rotation_deg_registered": pose_quantiles(reg, "model_sigma_rotation_deg"),
            "sigma_center_m_registered": pose_quantiles(reg, "sigma_center_m"),
            # the review page's overlay (validate stage) of each registered photo: the pose's check by eye
            "registered_with_overlay": sum(
                1
                for p, r in zip(paths, records, strict=True)
                if r["status"] == "registered" and any(layout.overlays_dir.glob(f"{p.stem}_*.png"))
            ),
        },
        # each registered pose: camera centre and optical axis in the scene's frame (ENU metres when metric)
        "registered_poses": {
            path.stem: pose_summary(r) for path, r in zip(paths, records, strict=True) if r["status"] == "registered"
        },
    }
    if layout.registration_joint.exists():
        out["joint"] = joint_summary(layout)
    if layout.splits.exists():  # the test split takes the registered photos accepted in review
        splits = read_json(layout.splits)
        out["split"] = {"test": splits["test"], "test_tiers": splits.get("test_tiers"), "how": splits.get("how")}
    if layout.audit.exists():
        audit = read_json(layout.audit)
        h = audit["historic"]
        out["audit_vs_truth"] = {
            "registered_pct_of_seeing": h["registered_pct_of_seeing"],
            "errors_enu": h["errors_enu"],
            "errors_after_best_sim3": h.get("errors_after_best_sim3"),
            "false_registrations": h["false_registrations"],
            "by_kind": h.get("by_kind"),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tag", required=True, help="results file suffix")
    ap.add_argument("scenes", nargs="+", metavar="LABEL=DIR")
    args = ap.parse_args()
    results, frames = {}, {}
    for item in args.scenes:
        label, _, path = item.partition("=")
        results[label] = summarise(Path(path))
        frames[label] = frame_poses(SceneLayout(Path(path)))
        r = results[label]["register"]
        print(f"{label}: model {results[label]['model']['registered']}/{results[label]['model']['images']} frames, "
              f"historic {r['registered']}/{r['historic']} registered, {r['refused']} refused "
              f"(max {r['max_inliers']} inliers)")  # fmt: skip
    comparison = across_builds(results, frames)
    for r in results.values():
        for pose in r["registered_poses"].values():
            del pose["_pose"]
    results["same_photo_across_builds"] = comparison
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / f"registration_learned_{args.tag}.json"
    write_json(out, results)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
