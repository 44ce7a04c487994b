"""Calibration of the registered poses' σ against the demo's exact truth, per registration tier.

Usage::

    python benchmark/bench_calibration.py [--root ROOT] [--build] [--tag demo]

Reads a built demo under ``ROOT/demo`` (``--build``, or no build there yet: runs ``histscene build demo --root
ROOT`` first, default config). For every historic photo with a pose (registered, or refused by the acceptance
rule) it compares the pose with ``demo_truth/cameras.parquet`` in ENU: centre error (m, 3-D distance) and
rotation error (°, geodesic angle), and the same after the audit's best-fit Sim3 of the model onto the truth
(the registration's error alone). Per tier (``exact``, ``coarse``) and for the refused poses by view kind:

- the published σ (``sigma_*``, with the GPS alignment's term) against the ENU error, and the σ within the
  model (``model_sigma_*``, what the tiers judge) against the error after the Sim3; the raw covariance too;
- the share of poses whose 2σ interval covers the true error (centre, rotation, both), calibrated and raw;
- whether any accepted pose's σ is beyond its tier's bound, and how many true errors exceed the bound;
- false registrations at the audit's (5°, 2 m) and poses whose error exceeds 3σ;
- how many of the historic photos each tier holds.

It also fits, from the σ terms each record stores (``sigma_terms``: covariance, bootstrap, alignment), the
smallest inflation per component for which 2σ covers ≥ 90 % of the poses that pass every rule except the σ
bounds, in-sample and leave-one-out. Writes ``benchmark/results/calibration_<tag>.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from histscene.build.audit import BEST_FIT_INLIER_M
from histscene.build.ingest import read_manifest
from histscene.build.pose_solve import Registration, acceptance, tier
from histscene.build.register import ground_height, learned_rule
from histscene.config import get_scene_config
from histscene.geometry import Pose, pose_from_rigid3d, ransac_sim3, rotation_angle_deg
from histscene.io import load_model
from histscene.layout import SceneLayout, read_json, write_json

RESULTS = Path(__file__).parent / "results"
FALSE = (5.0, 2.0)  # (°, m): the audit's false-registration threshold
COVERAGE_TARGET = 0.9


def _q(v) -> dict:
    v = np.asarray(v, float)
    v = v[np.isfinite(v)]
    if not len(v):
        return {"n": 0}
    return {"n": int(len(v)), "median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "max": float(v.max())}


def _nan(v) -> float:
    return np.nan if v is None else float(v)


def _joint_record(alone: Registration | None, attempt: dict) -> Registration | None:
    """A photo's record with the joint pose, σ and tier it was published with (registration/joint.json)."""
    if alone is None:
        return None
    keys = (
        "status", "failure_reason", "tier", "centre_std_m", "rotation_std_deg", "model_sigma_center_m",
        "model_sigma_rotation_deg", "sigma_center_m", "sigma_rotation_deg", "depth_spread", "distance_m",
    )  # fmt: skip
    pose = attempt["pose"]
    return dataclasses.replace(
        alone, **{k: attempt[k] for k in keys}, qvec_wxyz=list(pose["qvec_wxyz"]), tvec=list(pose["tvec"]),
        sigma_terms=None,
    )  # fmt: skip


def _rule(cfg, rec: Registration):
    """The acceptance rule the record was judged by (learned features: register.learned_rule)."""
    return learned_rule(cfg) if rec.features == "aliked-lightglue" else cfg


def _uninflated(terms: dict, *, alignment: bool) -> tuple[float, float]:
    """sqrt(max(covariance, bootstrap)² + alignment²) per component before the inflation (no alignment term:
    the σ within the model)."""
    out = []
    for k in ("centre_m", "rotation_deg"):
        photo = max(terms.get("covariance", {}).get(k, np.nan), terms.get("bootstrap", {}).get(k, -np.inf))
        out.append(float(np.hypot(photo, terms.get("alignment", {}).get(k, 0.0) if alignment else 0.0)))
    return out[0], out[1]


def _coverage(err_c, sig_c, err_r, sig_r) -> dict:
    c, r = err_c <= 2 * sig_c, err_r <= 2 * sig_r
    return {"centre": float(c.mean()), "rotation": float(r.mean()), "both": float((c & r).mean())}


def _group(rows: list[dict], bound: tuple[float, float] | None) -> dict:
    if not rows:
        return {"n": 0}
    every = pd.DataFrame(rows)
    # coverage is over the poses with a calibrated σ (none is made below the rule's inlier count)
    df = every[np.isfinite(every.sigma_c) & np.isfinite(every.sigma_r)]
    out = {
        "n": len(every),
        "n_with_calibrated_sigma": len(df),
        "image_ids": every.image_id.tolist(),
        "published": {
            "what": "the ENU pose's calibrated σ (sigma_center_m, sigma_rotation_deg, in gt/test.json) against "
            "its error in ENU",
            "stated_sigma_centre_m": _q(df.sigma_c),
            "stated_sigma_rotation_deg": _q(df.sigma_r),
            "true_error_centre_m": _q(df.err_c),
            "true_error_rotation_deg": _q(df.err_r),
            "error_over_sigma_centre": _q(df.err_c / df.sigma_c),
            "error_over_sigma_rotation": _q(df.err_r / df.sigma_r),
            "coverage_2sigma": _coverage(df.err_c, df.sigma_c, df.err_r, df.sigma_r),
            "coverage_2sigma_of_the_raw_covariance": _coverage(df.err_c, df.raw_c, df.err_r, df.raw_r),
            "beyond_3sigma": int(((df.err_c > 3 * df.sigma_c) | (df.err_r > 3 * df.sigma_r)).sum()),
        },
        "model": {
            "what": "the σ within the model (model_sigma_*, what the tiers judge) against the error after the "
            "best-fit Sim3 of the model onto the truth (the registration's error alone, as the audit fits it)",
            "stated_sigma_centre_m": _q(df.msig_c),
            "stated_sigma_rotation_deg": _q(df.msig_r),
            "true_error_centre_m": _q(df.fit_c),
            "true_error_rotation_deg": _q(df.fit_r),
            "coverage_2sigma": _coverage(df.fit_c, df.msig_c, df.fit_r, df.msig_r),
            "coverage_2sigma_of_the_raw_covariance": _coverage(df.fit_c, df.raw_c, df.fit_r, df.raw_r),
            "beyond_3sigma": int(((df.fit_c > 3 * df.msig_c) | (df.fit_r > 3 * df.msig_r)).sum()),
        },
        "false_registrations_5deg_2m": int(((df.err_r > FALSE[0]) | (df.err_c > FALSE[1])).sum()),
        "per_photo": every.drop(columns=["u_c", "u_r", "m_c", "m_r"]).round(4).to_dict(orient="records"),
    }
    if bound is not None:
        out["tier_bound"] = {"centre_m": bound[0], "rotation_deg": bound[1]}
        out["model_sigma_beyond_bound"] = int(((df.msig_c > bound[0]) | (df.msig_r > bound[1])).sum())
        out["published_sigma_beyond_bound"] = int(((df.sigma_c > bound[0]) | (df.sigma_r > bound[1])).sum())
        out["true_error_beyond_bound"] = int(((df.err_c > bound[0]) | (df.err_r > bound[1])).sum())
        out["true_error_beyond_2x_bound"] = int(((df.err_c > 2 * bound[0]) | (df.err_r > 2 * bound[1])).sum())
    return out


def _learned_by_spread(rows: list[dict], gate: float) -> dict:
    """The learned-feature poses with a calibrated σ (accepted or refused), below and above the depth spread the
    learned path's coarse tier needs (acceptance.learned_coarse_min_depth_spread): is their σ calibrated?"""
    below = [r for r in rows if not r["depth_spread"] >= gate]
    above = [r for r in rows if r["depth_spread"] >= gate]
    return {
        "what": "learned-feature poses with a calibrated σ, every status, split at the depth spread the learned "
        "coarse tier needs; the σ the evidence judges is the published one against the ENU error",
        "coarse_min_depth_spread": gate,
        "below": _group(below, None),
        "at_or_above": _group(above, None),
    }


def _fit(rows: list[dict], configured: dict[str, float]) -> dict:
    """Per σ (published vs ENU error, within the model vs error after the best-fit Sim3) and component: the
    smallest inflation with 2σ covering ≥ 90 % (in-sample), the leave-one-out coverage of that fit, and the
    coverage at the configured inflation."""
    if len(rows) < 3:
        return {"n": len(rows)}
    df = pd.DataFrame(rows)
    out = {"n": len(df), "image_ids": df.image_id.tolist(), "target": COVERAGE_TARGET}
    cases = (
        ("published", "centre", df.err_c, df.u_c), ("published", "rotation", df.err_r, df.u_r),
        ("model", "centre", df.fit_c, df.m_c), ("model", "rotation", df.fit_r, df.m_r),
    )  # fmt: skip
    for which, comp, err, u in cases:
        ratio = np.asarray(err / (2 * u), float)
        k = float(np.quantile(ratio, COVERAGE_TARGET, method="higher"))
        loo = [ratio[i] <= np.quantile(np.delete(ratio, i), COVERAGE_TARGET, method="higher") for i in range(len(df))]
        out.setdefault(which, {})[comp] = {
            "inflation_in_sample_90pct": k,
            "inflation_in_sample_95pct": float(np.quantile(ratio, 0.95, method="higher")),
            "inflation_covering_all": float(ratio.max()),
            "leave_one_out_coverage_of_the_90pct_fit": float(np.mean(loo)),
            "configured_inflation": configured[comp],
            "coverage_at_configured_inflation": float(np.mean(ratio <= configured[comp])),
        }
    return out


def _best_fit(layout: SceneLayout, truth: dict[str, Pose]):
    """The audit's best-fit Sim3 of the model's contemporary cameras onto the truth (audit.py)."""
    model = load_model(layout, frame="enu")
    contemporary = read_manifest(layout, "contemporary").set_index("path")
    est = {
        contemporary.loc[im.name, "image_id"]: pose_from_rigid3d(im.cam_from_world())
        for im in model.images.values()
        if im.has_pose and im.name in contemporary.index
    }
    ids = sorted(est)
    best, _ = ransac_sim3(
        np.stack([est[i].centre for i in ids]), np.stack([truth[i].centre for i in ids]),
        inlier_threshold=BEST_FIT_INLIER_M,
    )  # fmt: skip
    return best, model


def _test_tiers(layout: SceneLayout) -> dict | None:
    """The test split by tier (splits.json -> test_tiers; the review pre-screen decides which poses are test)."""
    if not layout.splits.exists():
        return None
    splits = read_json(layout.splits)
    tiers = splits.get("test_tiers") or {}
    return {"test": len(splits["test"]), "train": len(splits["train"])} | {
        t: sum(v == t for v in tiers.values()) for t in ("exact", "coarse")
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default="/tmp/histscene-calibration", help="data root holding the built demo")
    ap.add_argument("--build", action="store_true", help="run `histscene build demo --root ROOT` first")
    ap.add_argument("--tag", default="demo")
    args = ap.parse_args(argv)
    scene = get_scene_config("demo")
    layout = SceneLayout.of(scene.name, args.root)
    build_s = None
    if args.build or not layout.registration_work.exists():
        t0 = time.perf_counter()
        cmd = [sys.executable, "-m", "histscene.cli", "build", "demo", "--root", args.root]
        subprocess.run(cmd, check=True)
        build_s = time.perf_counter() - t0
    cfg = scene.build.register
    truth_df = pd.read_parquet(layout.truth_cameras).set_index("image_id")
    truths = {i: Pose.from_qt([t.qw, t.qx, t.qy, t.qz], [t.tx, t.ty, t.tz]) for i, t in truth_df.iterrows()}
    best, model = _best_fit(layout, truths)
    ground_z = ground_height(model)
    metric = bool(read_json(layout.alignment)["metric"])
    historic = truth_df.index[truth_df.role == "historic"]

    groups: dict[str, list] = {"exact": [], "coarse": []}
    learned: list[dict] = []  # learned-feature poses with a calibrated σ, accepted or not
    refused: dict[str, list] = {}
    candidates, counts = [], {"exact": 0, "coarse": 0, "refused": 0, "failed": 0}
    joint = read_json(layout.registration_joint) if layout.registration_joint.exists() else {}
    jointly = set(joint.get("registered_jointly", []))
    for image_id in sorted(historic):
        path = layout.registration_work / f"{image_id}.json"
        rec = Registration.from_json(read_json(path), str(path)) if path.exists() else None
        if image_id in jointly:  # the published pose is the joint one (registration/joint.json, the table)
            rec = _joint_record(rec, joint["photos"][image_id])
        if rec is None or rec.qvec_wxyz is None:
            counts["failed"] += 1
            continue
        t = truth_df.loc[image_id]
        truth = truths[image_id]
        pose = rec.pose()
        fitted = best.transform_pose(pose)
        row = {
            "image_id": image_id,
            "kind": str(t.get("kind", "")),
            "status": rec.status,
            "tier": rec.tier,
            "err_c": float(np.linalg.norm(pose.centre - truth.centre)),
            "err_r": float(rotation_angle_deg(pose.rotation, truth.rotation)),
            "fit_c": float(np.linalg.norm(fitted.centre - truth.centre)),
            "fit_r": float(rotation_angle_deg(fitted.rotation, truth.rotation)),
            "sigma_c": _nan(rec.sigma_center_m),
            "sigma_r": _nan(rec.sigma_rotation_deg),
            "msig_c": _nan(rec.model_sigma_center_m),
            "msig_r": _nan(rec.model_sigma_rotation_deg),
            "raw_c": rec.centre_std_m,
            "raw_r": rec.rotation_std_deg,
            "num_inliers": rec.num_inliers,
            "depth_spread": rec.depth_spread,
            "features": rec.features,
            "reached": "jointly" if image_id in jointly else "alone",
        }
        row["u_c"], row["u_r"] = _uninflated(rec.sigma_terms or {}, alignment=True)
        row["m_c"], row["m_r"] = _uninflated(rec.sigma_terms or {}, alignment=False)
        rule = _rule(cfg, rec)
        # passes every rule but the σ bounds: the population the tiers (and the inflation) are about
        unbounded = dataclasses.replace(rec, model_sigma_center_m=0.0, model_sigma_rotation_deg=0.0,
                                        centre_std_m=0.0, rotation_std_deg=0.0)  # fmt: skip
        row["passes_all_but_sigma"] = not acceptance(unbounded, rule, metric=metric, ground_z=ground_z)
        # the inflation fit and the depth-spread split are about the photo-by-photo σ: joint poses stay out
        if row["passes_all_but_sigma"] and rec.sigma_terms and image_id not in jointly:
            candidates.append(row)
        if rec.features == "aliked-lightglue" and rec.sigma_terms and image_id not in jointly:
            learned.append(row | {"status": rec.status, "reason": rec.failure_reason})
        if rec.status == "registered":
            # a joint pose's tier is the joint adjustment's (its own σ inflation, histscene.build.joint)
            assert image_id in jointly or rec.tier == tier(rec, rule, metric=metric), image_id
            groups[rec.tier].append(row)
            counts[rec.tier] += 1
        else:
            counts["refused"] += 1
            refused.setdefault(row["kind"] or "?", []).append(row | {"reason": rec.failure_reason})
    acc = cfg.acceptance
    bounds = {
        "exact": (acc.max_centre_std_m, acc.max_rotation_std_deg),
        "coarse": (acc.coarse_max_centre_std_m, acc.coarse_max_rotation_std_deg),
    }
    tiers = {t: _group(rows, bounds[t]) for t, rows in groups.items()}
    accepted = groups["exact"] + groups["coarse"]
    report = {
        "command": "python benchmark/bench_calibration.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "scene_dir": str(layout.dir),
        "frame": "ENU, metres; rotation: geodesic angle, degrees; centre: 3-D distance, metres",
        "truth": "demo_truth/cameras.parquet (exact)",
        "config": {"acceptance": dataclasses.asdict(acc), "uncertainty": dataclasses.asdict(cfg.uncertainty)},
        "historic_photos": int(len(historic)),
        "counts": counts,
        "tiers": tiers,
        "all_accepted": _group(accepted, None),
        "targets": {
            "published_coverage_2sigma_ge_90pct_every_tier": all(
                g.get("n", 0) == 0 or g["published"]["coverage_2sigma"]["both"] >= COVERAGE_TARGET
                for g in tiers.values()
            ),
            "model_coverage_2sigma_ge_90pct_every_tier": all(
                g.get("n", 0) == 0 or g["model"]["coverage_2sigma"]["both"] >= COVERAGE_TARGET for g in tiers.values()
            ),
            "no_model_sigma_beyond_its_tier_bound": all(
                g.get("model_sigma_beyond_bound", 0) == 0 for g in tiers.values()
            ),
            "no_published_sigma_beyond_its_tier_bound": all(
                g.get("published_sigma_beyond_bound", 0) == 0 for g in tiers.values()
            ),
            "false_registrations_5deg_2m": sum(g.get("false_registrations_5deg_2m", 0) for g in tiers.values()),
        },
        "refused_with_pose_by_kind": {k: _group(v, None) for k, v in sorted(refused.items())},
        "learned_by_depth_spread": _learned_by_spread(learned, cfg.acceptance.learned_coarse_min_depth_spread),
        "inflation_fit_on_candidates": _fit(
            candidates, {"centre": cfg.uncertainty.centre_inflation, "rotation": cfg.uncertainty.rotation_inflation}
        ),
        "test_split_by_tier": _test_tiers(layout),
        "build_seconds": build_s,
        "load_average": os.getloadavg(),
    }
    out = RESULTS / f"calibration_{args.tag}.json"
    write_json(out, report)
    print(f"wrote {out}")
    for t, g in tiers.items():
        for which in ("published", "model") if g.get("n") else ():
            h = g[which]
            cov = h["coverage_2sigma"]
            print(
                f"{t:>6} {which:>9}: {g['n']} photos; 2σ covers centre {100 * cov['centre']:.0f} %, rotation "
                f"{100 * cov['rotation']:.0f} %, both {100 * cov['both']:.0f} %; error median "
                f"{h['true_error_centre_m']['median']:.2f} m / {h['true_error_rotation_deg']['median']:.2f}°, "
                f"σ median {h['stated_sigma_centre_m']['median']:.2f} m / "
                f"{h['stated_sigma_rotation_deg']['median']:.2f}°"
            )
    print(f"counts of {len(historic)}: {counts}; targets: {report['targets']}")
    print(f"inflation fit: {report['inflation_fit_on_candidates']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
