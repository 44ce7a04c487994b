"""Registration ablation on a built scene: registered count per option, per-photo records and overlays.

Usage (after ``histscene build NAME --root ROOT`` has run reconstruct + align)::

    nice -n 10 python benchmark/bench_real.py --scene-dir ROOT/NAME --tag montbenon \\
        --overlays /tmp/overlays-montbenon [--variants naive global retrieval ...]

For each variant (``VARIANTS``: overrides of the scene's ``[build.register]``) every historic photo is
registered against the scene's ENU model with ``histscene.build.register.register_image``; nothing in the scene
folder is changed. Writes ``benchmark/results/registration_<tag>.json`` and ``.md`` (ablation table, per-photo
status, inliers, RMSE, focal; the scene's reconstruction and alignment figures). Overlays (the sparse model
projected with each accepted pose, over a thumbnail of the photo) go to ``--overlays``, outside the repository:
the photos of a real scene may not be redistributable. Where the scene has demo truth, pose errors against it
and the false-accept count beyond (5°, 2 m) are reported too.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from tqdm import tqdm

from histscene.build.align import read_alignment
from histscene.build.ingest import read_manifest
from histscene.build.point_index import PointIndex
from histscene.build.propagation import propagate
from histscene.build.register import ground_height, register_image
from histscene.config import load_config
from histscene.geometry import Pose
from histscene.io import load_model, read_grey, read_rgb
from histscene.layout import SceneLayout, read_json, write_json

RESULTS = Path(__file__).parent / "results"

# name -> RegisterConfig overrides (applied on top of the scene's config)
VARIANTS: dict[str, dict] = {
    "naive": {"naive": True, "matching": "global", "propagate": False},
    "global": {"matching": "global", "propagate": False},
    "retrieval": {"matching": "retrieval", "propagate": False},
    "retrieval+propagate": {"matching": "retrieval", "propagate": True},
    "retrieval+gamma": {"matching": "retrieval", "preprocess": "gamma+clahe", "propagate": False},
    "retrieval+border5": {"matching": "retrieval", "border_frac": 0.05, "propagate": False},
    "retrieval+dsp": {"matching": "retrieval", "domain_size_pooling": True, "propagate": False},
    "retrieval+top24": {"matching": "retrieval", "retrieval_top_k": 24, "propagate": False},
    "retrieval+ratio0.9": {"matching": "retrieval", "ratio_test": 0.9, "propagate": False},
}
FALSE_ACCEPT = (5.0, 2.0)  # degrees, metres: a registered pose beyond either is a false registration


def overlay(rgb: np.ndarray, pose: Pose, params: list[float], xyz: np.ndarray, thumb: int = 480) -> np.ndarray:
    """A thumbnail (long side ``thumb`` px) with the model points xyz (N, 3) projected by pose + (f, cx, cy)."""
    f, cx, cy = params[:3]
    cam = pose.transform(xyz)
    front = cam[:, 2] > 0.1
    uv = f * cam[front, :2] / cam[front, 2:3] + [cx, cy]
    h, w = rgb.shape[:2]
    s = thumb / max(h, w)
    img = cv2.resize(rgb, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    depth = cam[front, 2]
    order = np.argsort(-depth)
    near, far = np.percentile(depth, [5, 95]) if len(depth) else (1, 2)
    for i in order:
        x, y = uv[i] * s
        if 0 <= x < img.shape[1] and 0 <= y < img.shape[0]:
            t = float(np.clip((depth[i] - near) / max(far - near, 1e-6), 0, 1))
            cv2.circle(img, (int(x), int(y)), 1, (0, int(255 * (1 - t)), int(255 * t)), -1)
    return img


def truth_errors(layout: SceneLayout) -> dict[str, Pose] | None:
    if not layout.truth_cameras.exists():
        return None
    t = pd.read_parquet(layout.truth_cameras)
    return {r.image_id: Pose.from_qt([r.qw, r.qx, r.qy, r.qz], [r.tx, r.ty, r.tz]) for r in t.itertuples()}


def run_variant(name, cfg, manifest, layout, index, metric, ground_z, truth) -> dict:
    records, keeps = {}, {}
    for row in tqdm(list(manifest.itertuples()), desc=name, unit="img", disable=None):
        t0 = time.perf_counter()
        keeps[row.image_id] = {}
        grey = read_grey(layout.abs(row.path))
        rec = register_image(grey, index, cfg, metric=metric, ground_z=ground_z, keep=keeps[row.image_id])
        rec.seconds = round(time.perf_counter() - t0, 2)
        records[row.image_id] = rec
    reached = {i: "direct" if r.status == "registered" else None for i, r in records.items()}
    propagation_s = None
    if cfg.propagation.enabled:
        t0 = time.perf_counter()
        before = {i: r.status for i, r in records.items()}
        propagate(keeps, records, index, cfg, metric=metric, ground_z=ground_z)
        for i, r in records.items():
            r.seconds = 0.0 if r.seconds is None else r.seconds
            if before[i] != "registered" and r.status == "registered":
                reached[i] = "through historic"
        propagation_s = round(time.perf_counter() - t0, 1)
    records = {i: {**r.to_json(), "reached": reached[i]} for i, r in records.items()}
    if propagation_s is not None:
        records[next(iter(records))]["propagation_seconds"] = propagation_s
    for row in manifest.itertuples():
        rec = records[row.image_id]
        if truth is not None and rec["status"] == "registered" and row.image_id in truth:
            est = Pose.from_qt(rec["qvec_wxyz"], rec["tvec"])
            gt = truth[row.image_id]
            r = est.rotation @ gt.rotation.T
            rec["rotation_error_deg"] = float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))
            rec["centre_error_m"] = float(np.linalg.norm(est.centre - gt.centre))
    reg = [r for r in records.values() if r["status"] == "registered"]
    out = {
        "variant": name,
        "overrides": VARIANTS[name],
        "registered": len(reg),
        "through_historic": sum(r.get("reached") == "through historic" for r in reg),
        "refused": sum(r["status"] == "refused" for r in records.values()),
        "failed": sum(r["status"] == "failed" for r in records.values()),
        "median_inliers_registered": float(np.median([r["num_inliers"] for r in reg])) if reg else 0.0,
        "seconds_total": round(
            sum(r["seconds"] for r in records.values())
            + sum(r.get("propagation_seconds", 0) for r in records.values()),
            1,
        ),
        "records": records,
    }
    if truth is not None:
        errs = [(r["rotation_error_deg"], r["centre_error_m"]) for r in reg if "rotation_error_deg" in r]
        out["false_registrations"] = sum(a > FALSE_ACCEPT[0] or b > FALSE_ACCEPT[1] for a, b in errs)
        if errs:
            e = np.array(errs)
            out["median_rotation_error_deg"] = float(np.median(e[:, 0]))
            out["median_centre_error_m"] = float(np.median(e[:, 1]))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene-dir", type=Path, required=True, help="a built scene folder (ROOT/NAME)")
    ap.add_argument("--tag", required=True, help="results file suffix, e.g. montbenon")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--overlays", type=Path, help="folder for overlay thumbnails (outside the repository)")
    ap.add_argument("--overlay-variant", default="retrieval+propagate", help="whose accepted poses get overlays")
    ap.add_argument("--limit", type=int, help="only the first N historic photos (quick looks)")
    args = ap.parse_args(argv)

    layout = SceneLayout(args.scene_dir)
    scene = load_config(layout.config)
    alignment = read_alignment(layout)
    metric = bool(alignment["metric"])
    model = load_model(layout, frame="enu")
    manifest = read_manifest(layout, "historic")
    if args.limit:
        manifest = manifest.head(args.limit)
    t0 = time.perf_counter()
    index = PointIndex.build(model, layout.database)
    index_s = time.perf_counter() - t0
    ground_z = ground_height(model)
    truth = truth_errors(layout)
    results = []
    for name in args.variants:
        cfg = dataclasses.replace(scene.build.register, **VARIANTS[name])
        results.append(run_variant(name, cfg, manifest, layout, index, metric, ground_z, truth))
        print(f"{name}: {results[-1]['registered']}/{len(manifest)} registered", file=sys.stderr)

    recon = read_json(layout.reconstruct_report) if layout.reconstruct_report.exists() else {}
    summary = {
        "command": "python benchmark/bench_real.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "scene": scene.name,
        "historic_photos": len(manifest),
        "pose_convention": "cam_from_world, OpenCV axes, quaternion (w, x, y, z); ENU metres if metric",
        "reconstruct": {
            k: recon.get(k)
            for k in (
                "images",
                "registered",
                "registered_fraction",
                "models",
                "model_sizes",
                "pairing",
                "pairs",
                "panorama_focal",
                "seconds",
            )
        },  # fmt: skip
        "alignment": {k: alignment.get(k) for k in ("metric", "inliers", "gps_images", "residual_horizontal_m")},
        "index_seconds": round(index_s, 1),
        "variants": results,
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    write_json(RESULTS / f"registration_{args.tag}.json", summary)
    lines = [
        f"# Registration ablation: {scene.name}",
        "",
        f"`{summary['command']}`",
        "",
        "| variant | registered | of which through historic | refused | failed | median inliers | false (>5°/2 m) "
        "| s total |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        fa = r.get("false_registrations", "n/a")
        lines.append(
            f"| {r['variant']} | {r['registered']}/{len(manifest)} | {r['through_historic']} | {r['refused']} "
            f"| {r['failed']} | "
            f"{r['median_inliers_registered']:.0f} | {fa} | {r['seconds_total']} |"
        )
    by_name = {r["variant"]: r for r in results}
    show = by_name.get(args.overlay_variant, results[-1])
    lines += ["", f"## Per photo ({show['variant']})", ""]
    lines += ["| photo | status | reached | inliers | RMSE px | focal px | note |", "|---|---|---|---|---|---|---|"]
    for image_id, r in show["records"].items():
        note = (r.get("failure_reason") or "")[:90]
        lines.append(
            f"| {image_id} | {r['status']} | {r.get('reached') or ''} | {r.get('num_inliers', 0)} "
            f"| {r.get('reproj_rmse_px', float('nan')):.2f} | {r.get('focal_px', float('nan')):.0f} | {note} |"
        )
    (RESULTS / f"registration_{args.tag}.md").write_text("\n".join(lines) + "\n")

    if args.overlays:
        args.overlays.mkdir(parents=True, exist_ok=True)
        xyz = np.array([p.xyz for p in model.points3D.values()])
        paths = dict(zip(manifest["image_id"], manifest["path"], strict=True))
        for image_id, r in show["records"].items():
            if r["status"] != "registered" and "qvec_wxyz" not in r:
                continue
            pose = Pose.from_qt(r["qvec_wxyz"], r["tvec"])
            img = overlay(read_rgb(layout.abs(paths[image_id])), pose, r["params"], xyz)
            cv2.imwrite(str(args.overlays / f"{r['status']}_{image_id}.jpg"), img)
    print(json.dumps({r["variant"]: r["registered"] for r in results}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
