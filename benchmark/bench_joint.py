"""Joint registration of the historic photos (``[build.register.joint]``) against photo-by-photo registration, demo.

Usage::

    python benchmark/bench_joint.py --root /tmp/jroot          # builds the demo there first if it is absent

The demo scene under ``ROOT/demo`` (built with the defaults) is copied twice; in each copy the register stage
and what follows it for the audit are rerun (``histscene build CONFIG --root COPY --only register split audit
--overwrite``), once with the defaults (joint off) and once with ``[build.register.joint] enabled = true``.
Per run: photos registered (of those seeing the landmark), false registrations beyond (5°, 2 m), errors against
the exact truth (the audit's, ENU and after the best Sim3 of the model onto the truth), by kind of view, the
register stage's wall-clock seconds and the load average before and after. For the joint run also: the
sub-models (photos, attached or why not), and per photo of a sub-model the true error (ENU, degrees and metres)
and the σ of its joint pose (attached sub-models, also where refused) against its photo-by-photo pose and σ,
in particular the distant views; and what ``combine = "fill+better"`` would take from the same joint run.
Writes ``benchmark/results/joint_demo.json``.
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


def _run(base: Path, out: Path, extra_toml: str) -> dict:
    """Copy the built demo to ``out``, rerun its register stage with ``extra_toml`` added to its config."""
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(base / "demo", out / "demo")
    cfg = out / "demo.toml"
    cfg.write_text((base / "demo" / "config.toml").read_text() + "\n" + extra_toml)
    load_before = os.getloadavg()
    wall = _build([str(cfg), "--root", str(out), "--only", "register", "split", "audit", "--overwrite"])
    layout = SceneLayout(out / "demo")
    stage = read_json(layout.dir / "stages" / "register.done.json")
    audit = read_json(layout.audit)
    h = audit["historic"]
    summary = {
        "config_added": extra_toml.strip() or "(defaults)",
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
    """Per photo of a sub-model: true errors and σ of the joint pose against the photo-by-photo one."""
    layout = run_on["layout"]
    truth, kind = _truth(layout)
    joint = read_json(layout.registration_joint)
    alone = pd.read_parquet(run_off["layout"].registration).set_index("image_id")
    out = {}
    for photo, j in sorted(joint.get("photos", {}).items()):
        row = {"kind": kind.get(photo), "joint_status": j.get("status"), "joint_reason": j.get("failure_reason")}
        pose = j.get("pose") or {}
        if pose.get("qvec_wxyz"):
            e = _errors({photo: Pose.from_qt(pose["qvec_wxyz"], pose["tvec"])}, truth).iloc[0]
            row.update(joint_rot_err_deg=float(e.rot_deg), joint_centre_err_m=float(e.centre_m))
        row.update(joint_centre_std_m=j.get("centre_std_m"), joint_rotation_std_deg=j.get("rotation_std_deg"))
        a = alone.loc[photo]
        row["alone_status"] = a.status
        if a.status == "registered":
            e = _errors({photo: Pose.from_qt([a.qw, a.qx, a.qy, a.qz], [a.tx, a.ty, a.tz])}, truth).iloc[0]
            row.update(alone_rot_err_deg=float(e.rot_deg), alone_centre_err_m=float(e.centre_m))
        row.update(alone_centre_std_m=float(a.centre_std_m), alone_rotation_std_deg=float(a.rotation_std_deg))
        row.update({k: j.get(k) for k in ("sub_model", "sub_model_photos", "cross_temporal_photo", "direct_agreeing")})
        out[photo] = row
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", type=Path, required=True, help="folder with a built demo (built there if absent)")
    args = ap.parse_args()
    base = args.root
    built = None
    if not (base / "demo" / "stages" / "audit.done.json").exists():
        built = {"load_average_before": os.getloadavg(), "seconds": _build(["demo", "--root", str(base)])}
    off = _run(base, base.with_name(base.name + "-joint-off"), "")
    on = _run(base, base.with_name(base.name + "-joint-on"), "[build.register.joint]\nenabled = true\n")
    per_photo = _per_photo(on, off)
    joint = read_json(on["layout"].registration_joint)
    distant = {p: r for p, r in per_photo.items() if r["kind"] == "distant"}
    result = {
        "what": "demo: photo-by-photo registration (defaults) vs build.register.joint enabled, same built model",
        "command": f"python benchmark/bench_joint.py --root {base}",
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
    write_json(RESULTS / "joint_demo.json", result)
    print(f"wrote {RESULTS / 'joint_demo.json'}")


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
