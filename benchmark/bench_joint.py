"""Joint registration of the historic photos (``[build.register.joint]``) against photo-by-photo registration, demo.

Usage::

    python benchmark/bench_joint.py --root /tmp/jroot          # builds the demo there first if it is absent
    python benchmark/bench_joint.py --root /tmp/jroot --features aliked-lightglue   # every photo learned

The demo scene under ``ROOT/demo`` (built with the defaults) is copied to ``ROOT-joint-off``, where the register
stage and what follows it for the audit are rerun (``histscene build CONFIG --root COPY --only register split
audit --overwrite``) with joint registration off; that copy is copied again to ``ROOT-joint-on`` and rerun with
``[build.register.joint] enabled = true``, without ``--overwrite`` (every photo's own record is reused there: a
change of the joint settings alone keeps them, so the second run's register seconds are the joint step's).
``--features`` sets ``build.register.features`` in both (default: the scene's); with ``aliked-lightglue`` every
photo has learned cross-temporal observations, so every photo of a sub-model gets a joint pose and σ to check
against the truth.
Per run: photos registered (of those seeing the landmark), false registrations beyond (5°, 2 m), errors against
the exact truth (the audit's, ENU and after the best Sim3 of the model onto the truth), by kind of view, the
register stage's wall-clock seconds and the load average before and after. For the joint run also: the
sub-models (photos, attached or why not), and per photo of a sub-model the true error (ENU, degrees and metres)
and the σ of its joint pose (attached sub-models, also where refused) against its photo-by-photo pose and σ,
in particular the distant views; and what ``combine = "fill+better"`` would take from the same joint run.
Writes ``benchmark/results/joint_demo.json`` (``joint_demo_<features>.json`` with ``--features``).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from histscene.build.audit import _errors
from histscene.geometry import Pose
from histscene.layout import SceneLayout, read_json, write_json

RESULTS = Path(__file__).parent / "results"
CLI = [sys.executable, "-m", "histscene.cli"]


def _build(args: list[str]) -> float:
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    t0 = time.perf_counter()
    subprocess.run(CLI + ["build", *args], check=True, env=env)
    return time.perf_counter() - t0


def _config_with_joint(path: Path, joint: dict, features: str | None = None) -> str:
    """The scene config at ``path`` with ``[build.register.joint]`` fields (and ``features``) set, as TOML."""
    import dataclasses

    from histscene.config import dump_toml, get_scene_config

    scene = get_scene_config(str(path))
    reg = scene.build.register
    reg = dataclasses.replace(reg, joint=dataclasses.replace(reg.joint, **joint))
    if features:
        reg = dataclasses.replace(reg, features=features)
    return dump_toml(dataclasses.replace(scene, build=dataclasses.replace(scene.build, register=reg)))


def _run(base: Path, out: Path, joint: dict, features: str | None = None, *, overwrite: bool = True) -> dict:
    """Copy the built demo to ``out``, rerun its register stage with ``[build.register.joint]`` set to ``joint``
    (with ``--overwrite``: every photo registered again; without: the stages rerun as the config change asks)."""
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(base / "demo", out / "demo")
    cfg = out / "demo.toml"
    cfg.write_text(_config_with_joint(base / "demo" / "config.toml", joint, features))
    load_before = os.getloadavg()
    only = [str(cfg), "--root", str(out), "--only", "register", "split", "audit"]
    wall = _build(only + ["--overwrite"] * overwrite)
    layout = SceneLayout(out / "demo")
    stage = read_json(layout.dir / "stages" / "register.done.json")
    audit = read_json(layout.audit)
    h = audit["historic"]
    summary = {
        "build.register.joint": joint or "(defaults)",
        "build.register.features": features or "(the scene's)",
        "registered": h["registered"],
        "registered_seeing_landmark": h["registered_seeing_landmark"],
        "see_landmark": h["see_landmark"],
        "false_registrations": h["false_registrations"],
        "by_kind": h["by_kind"],
        "errors_enu": h["errors_enu"],
        "errors_after_best_sim3": h["errors_after_best_sim3"],
        "register_stage_seconds": stage["seconds"],
        "build_command_seconds": wall,
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "report": read_json(layout.registration_report),
    }
    return {"summary": summary, "layout": layout, "audit": audit}


def _truth(layout: SceneLayout) -> tuple[dict[str, Pose], pd.Series]:
    df = pd.read_parquet(layout.truth_cameras)
    poses = {r.image_id: Pose.from_qt([r.qw, r.qx, r.qy, r.qz], [r.tx, r.ty, r.tz]) for r in df.itertuples()}
    return poses, df.set_index("image_id")["kind"]


def _per_photo(run_on: dict, run_off: dict) -> dict:
    """Per photo of a sub-model: true errors and σ of the joint pose against the photo-by-photo one.

    Errors ENU (``*_err_*``, against the published σ ``*_sigma_*``, which holds the alignment's spread) and after
    the best-fit Sim3 of the model onto the truth (``*_fit_err_*``, the registration's error alone, against the σ
    within the model ``*_model_sigma_*``), as ``bench_calibration.py`` pairs them."""
    from bench_calibration import _best_fit

    layout = run_on["layout"]
    truth, kind = _truth(layout)
    best, _ = _best_fit(layout, truth)
    joint = read_json(layout.registration_joint)
    alone = pd.read_parquet(run_off["layout"].registration).set_index("image_id")

    def errors(prefix: str, pose: Pose, photo: str) -> dict:
        e = _errors({photo: pose}, truth).iloc[0]
        f = _errors({photo: best.transform_pose(pose)}, truth).iloc[0]
        return {
            f"{prefix}_rot_err_deg": float(e.rot_deg), f"{prefix}_centre_err_m": float(e.centre_m),
            f"{prefix}_fit_rot_err_deg": float(f.rot_deg), f"{prefix}_fit_centre_err_m": float(f.centre_m),
        }  # fmt: skip

    out = {}
    for photo, j in sorted(joint.get("photos", {}).items()):
        row = {"kind": kind.get(photo), "joint_status": j.get("status"), "joint_reason": j.get("failure_reason")}
        pose = j.get("pose") or {}
        if pose.get("qvec_wxyz"):
            row.update(errors("joint", Pose.from_qt(pose["qvec_wxyz"], pose["tvec"]), photo))
        row.update(joint_centre_std_m=j.get("centre_std_m"), joint_rotation_std_deg=j.get("rotation_std_deg"))
        row.update(
            joint_tier=j.get("tier"), joint_model_sigma_centre_m=j.get("model_sigma_center_m"),
            joint_model_sigma_rotation_deg=j.get("model_sigma_rotation_deg"), joint_depth_spread=j.get("depth_spread"),
            joint_sigma_centre_m=j.get("sigma_center_m"), joint_sigma_rotation_deg=j.get("sigma_rotation_deg"),
            joint_distance_m=j.get("distance_m"),
        )  # fmt: skip
        a = alone.loc[photo]
        row["alone_status"] = a.status
        if a.status == "registered":
            row.update(errors("alone", Pose.from_qt([a.qw, a.qx, a.qy, a.qz], [a.tx, a.ty, a.tz]), photo))
            row.update(alone_model_sigma_centre_m=float(a.model_sigma_center_m),
                       alone_model_sigma_rotation_deg=float(a.model_sigma_rotation_deg))  # fmt: skip
        row.update(alone_centre_std_m=float(a.centre_std_m), alone_rotation_std_deg=float(a.rotation_std_deg))
        row.update({k: j.get(k) for k in ("sub_model", "sub_model_photos", "cross_temporal_photo", "direct_agreeing")})
        out[photo] = row
    return out


def _joint_calibration(per_photo: dict) -> dict:
    """The calibrated joint σ against the true error of every joint pose that has one, as ``bench_calibration.py``
    pairs them: the published σ against the ENU error, the σ within the model against the error after the
    best-fit Sim3; 2σ coverage of centre and rotation, accepted poses by tier and all of them (refused ones too),
    and the inflation each would need for 2σ to cover 90 % of them."""

    def cover(rows: list[dict], err: str, sig: str) -> dict:
        if not rows:
            return {"n": 0}
        c = np.array([r[f"{err}centre_err_m"] / (2 * r[f"{sig}centre_m"]) for r in rows])
        r_ = np.array([r[f"{err}rot_err_deg"] / (2 * r[f"{sig}rotation_deg"]) for r in rows])
        return {
            "n": len(rows),
            "centre_within_2sigma_pct": 100.0 * float(np.mean(c <= 1)),
            "rotation_within_2sigma_pct": 100.0 * float(np.mean(r_ <= 1)),
            "both_within_2sigma_pct": 100.0 * float(np.mean((c <= 1) & (r_ <= 1))),
            "worst_centre_err_over_sigma": 2 * float(c.max()),
            "worst_rotation_err_over_sigma": 2 * float(r_.max()),
            "inflation_for_90pct": {
                "centre": float(np.quantile(c, 0.9, method="higher")),
                "rotation": float(np.quantile(r_, 0.9, method="higher")),
            },
        }

    rows = [r for r in per_photo.values() if r.get("joint_model_sigma_centre_m") and "joint_centre_err_m" in r]
    accepted = [r for r in rows if r["joint_status"] == "registered"]
    out = {"sigma": "calibrated joint σ (covariance and joint bootstrap, inflated)"}
    for name, err, sig in (
        ("published_vs_enu_error", "joint_", "joint_sigma_"),
        ("model_vs_error_after_best_sim3", "joint_fit_", "joint_model_sigma_"),
    ):
        out[name] = {
            "accepted_by_tier": {t: cover([r for r in accepted if r["joint_tier"] == t], err, sig)
                                 for t in ("exact", "coarse")},
            "all_with_sigma": cover(rows, err, sig),
        }  # fmt: skip
    alone = [r for r in per_photo.values() if r["alone_status"] == "registered" and "alone_fit_centre_err_m" in r]
    out["photo_by_photo_same_photos"] = {
        "model_vs_error_after_best_sim3": cover(alone, "alone_fit_", "alone_model_sigma_"),
    }
    out["accepted_beyond_2m_or_5deg"] = sorted(
        p
        for p, r in per_photo.items()
        if r["joint_status"] == "registered" and (r["joint_centre_err_m"] > 2.0 or r["joint_rot_err_deg"] > 5.0)
    )
    return out


def _fill_better(per_photo: dict) -> dict:
    """What ``combine = "fill+better"`` would replace (joint σ of centre and rotation both smaller), same run."""
    taken = {
        p: r
        for p, r in per_photo.items()
        if r["joint_status"] == "registered"
        and r["alone_status"] == "registered"
        and r["joint_centre_std_m"] < r["alone_centre_std_m"]
        and r["joint_rotation_std_deg"] < r["alone_rotation_std_deg"]
    }
    return {
        "replaced": sorted(taken),
        "rot_err_deg_alone_vs_joint": {p: [r["alone_rot_err_deg"], r["joint_rot_err_deg"]] for p, r in taken.items()},
        "centre_err_m_alone_vs_joint": {
            p: [r["alone_centre_err_m"], r["joint_centre_err_m"]] for p, r in taken.items()
        },
    }


def offline_variant(scene_dir: Path, overrides: dict[str, str]) -> dict:
    """The joint step alone, rerun with ``[build.register.joint]`` overrides on a register stage's saved features.

    Same code path as the register stage's joint step (:func:`histscene.build.joint.register_jointly`, then
    :func:`~histscene.build.joint.combine`) on the photo-by-photo records and features in ``registration/work``;
    nothing of the scene folder is changed. Errors against the exact truth, ENU.
    """
    import dataclasses
    import tempfile

    from histscene.build.audit import FALSE_REGISTRATION
    from histscene.build.joint import combine, register_jointly
    from histscene.build.point_index import PointIndex
    from histscene.build.pose_solve import Registration
    from histscene.build.propagation import load_keep
    from histscene.build.register import ground_height
    from histscene.config import get_scene_config
    from histscene.io import load_model

    layout = SceneLayout(scene_dir)
    cfg = get_scene_config(str(scene_dir / "config.toml")).build.register
    jc = cfg.joint
    values = {k: type(getattr(jc, k))(v) if not isinstance(getattr(jc, k), bool) else v == "true"
              for k, v in overrides.items()}  # fmt: skip
    cfg = dataclasses.replace(cfg, joint=dataclasses.replace(jc, **values))
    model = load_model(layout, frame="enu")
    index = PointIndex.build(model, layout.database)
    records, keeps = {}, {}
    for f in sorted(layout.registration_work.glob("*.json")):
        records[f.stem] = Registration.from_json(read_json(f))
        keeps[f.stem] = load_keep(f.with_suffix(".npz"))
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        joint, report = register_jointly(
            {k: v for k, v in keeps.items() if v is not None}, records, index.xyz, cfg, metric=True,
            ground_z=ground_height(model), tmp=Path(tmp),
        )  # fmt: skip
    combined, taken = combine(records, joint, cfg.joint)
    truth, kind = _truth(layout)
    est = {i: r.pose() for i, r in combined.items() if r.status == "registered"}
    err = _errors(est, truth)
    false = err[(err.rot_deg > FALSE_REGISTRATION[0]) | (err.centre_m > FALSE_REGISTRATION[1])]
    attempts = {}
    for photo, j in joint.items():
        row = {"kind": kind.get(photo), "status": j.status, "reason": j.failure_reason}
        row.update(alone=records[photo].status, centre_std_m=j.centre_std_m, rotation_std_deg=j.rotation_std_deg)
        if j.qvec_wxyz is not None:
            e = _errors({photo: j.pose()}, truth).iloc[0]
            row.update(rot_err_deg=float(e.rot_deg), centre_err_m=float(e.centre_m))
        attempts[photo] = row
    return {
        "overrides": overrides,
        "registered": len(est),
        "registered_jointly": sorted(taken),
        "false_registrations": false.image_id.tolist(),
        "rotation_err_deg_median_enu": float(err.rot_deg.median()) if len(err) else None,
        "centre_err_m_median_enu": float(err.centre_m.median()) if len(err) else None,
        "joint_seconds": report["seconds"],
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "joint_report": report,
        "joint_attempts": attempts,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", type=Path, required=True, help="folder with a built demo (built there if absent)")
    ap.add_argument(
        "--offline-variant", nargs="+", metavar="KEY=VALUE",
        help="instead: rerun only the joint step on ROOT-joint-on/demo's saved features with these "
        "[build.register.joint] overrides; added to the results file under offline_variants",
    )  # fmt: skip
    ap.add_argument("--features", help="build.register.features for both runs (default: the scene's)")
    ap.add_argument(
        "--rescore", action="store_true",
        help="score the two runs already in ROOT[-FEATURES]-joint-off / -joint-on again (nothing rerun); the "
        "results file's run summaries are kept",
    )  # fmt: skip
    ap.add_argument(
        "--joint-only", action="store_true",
        help="rerun only the joint run, from the photo-by-photo run already in ROOT[-FEATURES]-joint-off",
    )  # fmt: skip
    args = ap.parse_args()
    if args.offline_variant:
        scene_dir = args.root.with_name(args.root.name + "-joint-on") / "demo"
        overrides = dict(kv.split("=", 1) for kv in args.offline_variant)
        path = RESULTS / "joint_demo.json"
        result = read_json(path)
        variant = offline_variant(scene_dir, overrides)
        variant["command"] = f"python benchmark/bench_joint.py --root {args.root} --offline-variant " + " ".join(
            args.offline_variant
        )
        result.setdefault("offline_variants", []).append(variant)
        write_json(path, result)
        print(f"added a variant to {path}")
        return
    base = args.root
    built = None
    if not (base / "demo" / "stages" / "audit.done.json").exists():
        built = {"load_average_before": os.getloadavg(), "seconds": _build(["demo", "--root", str(base)])}
    suffix = f"-{args.features}" if args.features else ""
    off_root = base.with_name(base.name + suffix + "-joint-off")
    on_root = base.with_name(base.name + suffix + "-joint-on")
    name = f"joint_demo_{args.features}.json" if args.features else "joint_demo.json"
    if args.rescore or args.joint_only:
        kept = read_json(RESULTS / name)
        built = kept["fresh_build"]
        off = {"summary": kept["photo_by_photo"], "layout": SceneLayout(off_root / "demo")}
        on = {"summary": kept["joint"], "layout": SceneLayout(on_root / "demo")}
        if args.joint_only:
            on = _run(off_root, on_root, {"enabled": True}, args.features, overwrite=False)
    else:
        off = _run(base, off_root, {"enabled": False}, args.features)
        on = _run(off_root, on_root, {"enabled": True}, args.features, overwrite=False)
    per_photo = _per_photo(on, off)
    joint = read_json(on["layout"].registration_joint)
    distant = {p: r for p, r in per_photo.items() if r["kind"] == "distant"}
    result = {
        "what": "demo: photo-by-photo registration (joint off) vs build.register.joint enabled, same built model",
        "command": f"python benchmark/bench_joint.py --root {base}"
        + (f" --features {args.features}" if args.features else ""),
        "machine": "shared 2-core development machine; timings under the load averages given (not speed figures)",
        "fresh_build": built,
        "photo_by_photo": off["summary"],
        "joint": on["summary"],
        "joint_report": {k: v for k, v in joint.items() if k != "photos"},
        "per_photo_in_sub_models": per_photo,
        "distant_views": {
            "in_demo": int(sum(1 for _, r in _truth(on["layout"])[1].items() if r == "distant")),
            "in_attached_sub_models": distant,
        },
        "joint_sigma_calibration": _joint_calibration(per_photo),
        "combine_fill_better_from_same_run": _fill_better(per_photo),
        "sigma_joint_vs_alone_both_registered": {
            p: {
                "centre_std_m": [r["alone_centre_std_m"], r["joint_centre_std_m"]],
                "rotation_std_deg": [r["alone_rotation_std_deg"], r["joint_rotation_std_deg"]],
            }
            for p, r in per_photo.items()
            if r["alone_status"] == "registered" and r["joint_status"] == "registered"
        },
        "median_true_error_both_registered": _medians(per_photo),
    }
    RESULTS.mkdir(exist_ok=True)
    write_json(RESULTS / name, result)
    print(f"wrote {RESULTS / name}")


def _medians(per_photo: dict) -> dict:
    both = [r for r in per_photo.values() if r["alone_status"] == "registered" and r["joint_status"] == "registered"]
    if not both:
        return {"n": 0}
    return {
        "n": len(both),
        "rot_err_deg_alone_vs_joint": [float(np.median([r[k] for r in both])) for k in ("alone_rot_err_deg",
                                                                                        "joint_rot_err_deg")],
        "centre_err_m_alone_vs_joint": [float(np.median([r[k] for r in both])) for k in ("alone_centre_err_m",
                                                                                         "joint_centre_err_m")],
    }  # fmt: skip


if __name__ == "__main__":
    main()
