"""Stage *audit* (demo scenes only): how far the dataset's ground truth is from the exact truth.

The demo knows every image's true pose (``demo_truth/cameras.parquet``). After the GPS alignment to ENU, this
stage compares the reconstruction and every registered historic pose with the truth and writes
``audit.json``: contemporary registered %, historic registered % (of those that see the landmark), median and
90th-percentile rotation (°) and camera-centre (m) errors, false registrations beyond (5°, 2 m), and the
alignment residual. Errors are also given after a best-fit Sim3 of the model onto the truth, which separates
registration error from GPS-alignment error. The scene extent used for relative errors is the diagonal of the
bounding box of all true camera centres and of the monument (metres).
"""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd

from histscene.build.align import read_alignment
from histscene.build.ingest import read_manifest
from histscene.build.register import read_registration
from histscene.config import SceneConfig
from histscene.geometry import Pose, pose_from_rigid3d, ransac_sim3, rotation_angle_deg
from histscene.io import load_model
from histscene.layout import SceneLayout, read_json, write_json

log = logging.getLogger("histscene.audit")

FALSE_REGISTRATION = (
    5.0,
    2.0,
)  # (degrees, metres): a registered pose worse than this is a false registration
BEST_FIT_INLIER_M = 2.0  # the best-fit Sim3 onto the truth ignores contemporary centres farther off than this


def _errors(est: dict[str, Pose], truth: dict[str, Pose]) -> pd.DataFrame:
    ids = sorted(set(est) & set(truth))
    if not ids:
        return pd.DataFrame(columns=["image_id", "rot_deg", "centre_m"])
    r_e = np.stack([est[i].rotation for i in ids])
    r_t = np.stack([truth[i].rotation for i in ids])
    c_e = np.stack([est[i].centre for i in ids])
    c_t = np.stack([truth[i].centre for i in ids])
    return pd.DataFrame(
        {
            "image_id": ids,
            "rot_deg": rotation_angle_deg(r_e, r_t),
            "centre_m": np.linalg.norm(c_e - c_t, axis=1),
        }
    )


def _stats(err: pd.DataFrame, extent: float) -> dict:
    if len(err) == 0:
        return {"n": 0}
    return {
        "n": len(err),
        "rotation_deg": {"median": float(err.rot_deg.median()), "p90": float(err.rot_deg.quantile(0.9))},
        "centre_m": {"median": float(err.centre_m.median()), "p90": float(err.centre_m.quantile(0.9))},
        "centre_pct_of_extent": {
            "median": float(100 * err.centre_m.median() / extent),
            "p90": float(100 * err.centre_m.quantile(0.9) / extent),
        },
    }


def _targets_quality(layout: SceneLayout) -> dict | None:
    """Precision / recall of the filtered targets for 'sees the landmark' (None when the filter has not run)."""
    if not layout.targets.exists():
        return None
    from histscene.features.truth import selection_quality

    return selection_quality(layout)


def _write_exact_gt(layout: SceneLayout, truth_df: pd.DataFrame) -> str | None:
    """gt/test-exact.json: the test queries with their *exact* demo poses instead of the registered ones.

    On the demo, scoring against it measures a method against the truth, not against the SIFT registration
    (which the sift_pnp baseline would otherwise reproduce exactly).
    """
    path = layout.ground_truth("test")
    if not path.exists():
        return None
    gt = read_json(path)
    truth = truth_df.set_index("image_id")
    queries = {}
    for qid in gt["queries"]:
        r = truth.loc[qid.split("/", 1)[1]]
        queries[qid] = {
            "qvec_wxyz": [float(r.qw), float(r.qx), float(r.qy), float(r.qz)],
            "tvec": [float(r.tx), float(r.ty), float(r.tz)],
            "camera": {"model": "PINHOLE", "width": int(r.width), "height": int(r.height),
                       "params": [float(r.fx), float(r.fy), float(r.cx), float(r.cy)]},
        }  # fmt: skip
    exact = dict(gt, split="test-exact", queries=queries, how=gt.get("how", "") + "; poses: exact demo truth")
    exact["dataset_version"] = f"{gt['dataset_version']}-exact"
    write_json(layout.ground_truth("test-exact"), exact)
    return layout.rel(layout.ground_truth("test-exact"))


def run(*, scene: SceneConfig, layout: SceneLayout, overwrite: bool = False) -> dict:
    if not layout.truth_cameras.exists():
        log.info("audit: no demo truth in this scene folder (only the demo has exact truth): skipped")
        return {"skipped": "no demo truth"}
    truth_df = pd.read_parquet(layout.truth_cameras)
    truth = {r.image_id: Pose.from_qt([r.qw, r.qx, r.qy, r.qz], [r.tx, r.ty, r.tz]) for r in truth_df.itertuples()}
    alignment = read_alignment(layout)
    model = load_model(layout, frame="enu")
    contemporary = read_manifest(layout, "contemporary").set_index("path")
    reg = read_registration(layout)

    cont_est = {}
    for image in model.images.values():
        if image.has_pose and image.name in contemporary.index:
            cont_est[contemporary.loc[image.name, "image_id"]] = pose_from_rigid3d(image.cam_from_world())
    hist_est = {
        r.image_id: Pose.from_qt([r.qw, r.qx, r.qy, r.qz], [r.tx, r.ty, r.tz])
        for r in reg[reg.status == "registered"].itertuples()
    }
    centres = np.stack([p.centre for p in truth.values()])
    lo, hi = centres.min(0), centres.max(0)
    extent = float(np.linalg.norm(np.maximum(hi, 1.0) - np.minimum(lo, -1.0)))

    role = truth_df.set_index("image_id")["role"]
    sees = truth_df.set_index("image_id")["sees_landmark"].astype(bool)
    n_cont = int((role == "contemporary").sum())
    kind = truth_df.set_index("image_id")["kind"] if "kind" in truth_df else pd.Series("", index=role.index)
    cont_seeing = [i for i in role.index if role[i] == "contemporary" and sees[i]]
    hist_seeing = [i for i in role.index if role[i] == "historic" and sees[i]]
    hist_reg_seeing = [i for i in hist_seeing if i in hist_est]

    # errors in the GPS-aligned ENU frame (what the dataset publishes) ...
    err_c = _errors(cont_est, truth)
    err_h = _errors(hist_est, truth)
    # ... and after a best-fit Sim3 of the model onto the truth (registration error alone)
    # robust: a contemporary image SfM placed wrongly (a distractor tens of metres off) must not bend the fit
    ids = sorted(cont_est)
    best, fit_inliers = ransac_sim3(
        np.stack([cont_est[i].centre for i in ids]),
        np.stack([truth[i].centre for i in ids]),
        inlier_threshold=BEST_FIT_INLIER_M,
    )
    fit_c = _errors({i: best.transform_pose(p) for i, p in cont_est.items()}, truth)
    fit_h = _errors({i: best.transform_pose(p) for i, p in hist_est.items()}, truth)
    false_reg = err_h[(err_h.rot_deg > FALSE_REGISTRATION[0]) | (err_h.centre_m > FALSE_REGISTRATION[1])]
    false_cont = err_c[(err_c.rot_deg > FALSE_REGISTRATION[0]) | (err_c.centre_m > FALSE_REGISTRATION[1])]

    report = {
        "frame": "ENU (metres), after the GPS alignment",
        "pose_convention": "cam_from_world, OpenCV axes",
        "scene_extent_m": extent,
        "metric": bool(alignment["metric"]),
        "alignment_residual_m": alignment.get("residual_horizontal_m"),
        "alignment_error_vs_truth": {
            "scale_error_pct": float(100 * (best.scale - 1.0)),
            "rotation_deg": float(rotation_angle_deg(best.rotation, np.eye(3))),
            "translation_m": float(np.linalg.norm(best.translation)),
        },
        "contemporary": {
            "images": n_cont,
            "registered": len(cont_est),
            "registered_pct": 100.0 * len(cont_est) / max(n_cont, 1),
            "see_landmark": len(cont_seeing),
            "registered_pct_of_seeing": 100.0 * sum(i in cont_est for i in cont_seeing) / max(len(cont_seeing), 1),
            "distractors_registered": int(sum(i in cont_est for i in role.index if kind[i] == "distractor")),
            "distractors": int((kind == "distractor").sum()),
            "errors_enu": _stats(err_c, extent),
            "errors_after_best_sim3": _stats(fit_c, extent),
            "best_sim3_inliers": int(fit_inliers.sum()),
            "false_registrations": {"count": len(false_cont), "image_ids": false_cont.image_id.tolist()},
        },
        "historic": {
            "images": int((role == "historic").sum()),
            "see_landmark": len(hist_seeing),
            "registered": len(hist_est),
            "registered_seeing_landmark": len(hist_reg_seeing),
            "registered_pct_of_seeing": 100.0 * len(hist_reg_seeing) / max(len(hist_seeing), 1),
            "errors_enu": _stats(err_h, extent),
            "errors_after_best_sim3": _stats(fit_h, extent),
            "by_kind": {
                k: {
                    "images": int(sum(kind[i] == k for i in hist_seeing)),
                    "registered": int(sum(kind[i] == k for i in hist_reg_seeing)),
                }
                for k in dict.fromkeys(kind[i] for i in hist_seeing)
            },
            "false_registrations": {
                "threshold": {"rotation_deg": FALSE_REGISTRATION[0], "centre_m": FALSE_REGISTRATION[1]},
                "count": len(false_reg),
                "image_ids": false_reg.image_id.tolist(),
            },
            "per_image": err_h.round(4).to_dict(orient="records"),
        },
    }
    report["targets"] = _targets_quality(layout)
    report["exact_ground_truth"] = _write_exact_gt(layout, truth_df)
    write_json(layout.audit, report)
    return {k: v for k, v in report.items() if k != "historic"} | {
        "historic": {k: v for k, v in report["historic"].items() if k != "per_image"}
    }


def format_audit(report: dict) -> str:
    """The audit as a short human-readable block (every number with its unit and frame)."""
    if "contemporary" not in report:
        return "audit: skipped (no demo truth)"
    c, h = report["contemporary"], report["historic"]
    lines = [
        "Audit against the demo's exact truth (ENU frame, metres; after GPS alignment)",
        f"  contemporary registered : {c['registered']}/{c['images']} ({c['registered_pct']:.1f} %); "
        f"{c.get('registered_pct_of_seeing', float('nan')):.1f} % of those seeing the landmark, "
        f"{c.get('distractors_registered', '?')}/{c.get('distractors', '?')} distractor views",
        f"  historic registered     : {h['registered_seeing_landmark']}/{h['see_landmark']} of those seeing the "
        f"landmark ({h['registered_pct_of_seeing']:.1f} %); {h['registered']} registered in all",
    ]
    for label, key in (("contemporary", c), ("historic", h)):
        e = key["errors_enu"]
        if e.get("n"):
            lines.append(
                f"  {label:<12} error     : rotation median {e['rotation_deg']['median']:.3f}° / p90 "
                f"{e['rotation_deg']['p90']:.3f}°, centre median {e['centre_m']['median']:.3f} m / p90 "
                f"{e['centre_m']['p90']:.3f} m ({e['centre_pct_of_extent']['median']:.2f} % of the "
                f"{report['scene_extent_m']:.0f} m extent)"
            )
    if h.get("by_kind"):
        parts = ", ".join(f"{k} {v['registered']}/{v['images']}" for k, v in h["by_kind"].items())
        lines.append(f"  historic by view kind   : {parts}")
    for label, key in (("contemporary", c), ("historic", h)):
        e = key.get("errors_after_best_sim3", {})
        if e.get("n"):
            lines.append(
                f"  {label:<12} after Sim3: rotation median {e['rotation_deg']['median']:.3f}°, centre median "
                f"{e['centre_m']['median']:.3f} m (model fitted onto the truth: registration error alone)"
            )
    r = report.get("alignment_residual_m") or {}
    if r:
        lines.append(
            f"  alignment residual      : median {r['median']:.2f} m, p90 {r['p90']:.2f} m (GPS vs model, horizontal)"
        )
    a = report["alignment_error_vs_truth"]
    lines.append(
        f"  alignment vs truth      : rotation {a['rotation_deg']:.3f}°, translation {a['translation_m']:.2f} m, "
        f"scale {a['scale_error_pct']:+.2f} %"
    )
    t = report.get("targets")
    if t:
        lines.append(
            f"  target filter           : kept {t.get('kept', '?')} contemporary images; precision "
            f"{t.get('precision', float('nan')):.2f}, recall {t.get('recall', float('nan')):.2f}, ROC AUC "
            f"{t.get('roc_auc_nearest_distance', float('nan')):.2f} for 'sees the landmark' ({t.get('embedder_used')})"
        )
    fr = h["false_registrations"]
    fc = c.get("false_registrations", {})
    lines.append(
        f"  false registrations     : {fr['count']} historic beyond ({fr['threshold']['rotation_deg']}°, "
        f"{fr['threshold']['centre_m']} m); contemporary: {fc.get('count', '?')}"
        + (f" ({', '.join(fc['image_ids'])})" if fc.get("image_ids") else "")
    )
    return "\n".join(lines)
