"""validate-poses: speed on the demo, and how far its diagnostics and pre-screen can be trusted.

1. timing: ``validate_poses`` on a built demo scene (a private copy of its inputs, so the scene folder is not
   touched), sparse renderer; target <= 60 s on the 2-core development machine.
2. trust: the demo knows every true pose. Each historic demo image is scored at its true pose perturbed by
   known rotations (about a random axis) and centre shifts (random direction); we report how each diagnostic
   responds and the pre-screen's precision / recall at keeping poses within (1 deg, 0.5 m) of the truth.

With a built scene (``--scene-dir``, default histscene-data/demo) the sparse model is the scene's SfM model in
ENU and the queries are its historic images at the demo truth (so alignment and SfM errors are part of the
test, as in real use). Without one, ``--generator`` builds an ideal point cloud from the demo generator itself
(back-projected depth of contemporary renders) and grey historic-epoch renders; the results say which.

Writes benchmark/results/validate_timing.json and validate_trust.{json,csv,png} (built scene) or
validate_trust_generator.{json,csv,png} (generator).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from histscene.geometry import Pose, Sim3, look_at_cam_from_world, umeyama
from histscene.io import load_model, read_rgb
from histscene.layout import SceneLayout, write_json
from histscene.render.sparse import SparseRenderer, load_points
from histscene.review.prescreen import PrescreenConfig, prescreen
from histscene.review.validation import Query, ValidateConfig, check_image, validate_poses

RESULTS = Path(__file__).parent / "results"
ROT_DEG = [0.0, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0]  # rotation-only perturbations (centre unchanged)
TRANS_M = [0.1, 0.25, 0.5, 1.0, 2.0, 5.0]  # centre-only perturbations (rotation unchanged)
BOTH = [(0.5, 0.25), (1.0, 0.5), (2.0, 1.0), (5.0, 2.0), (10.0, 5.0)]  # combined (deg, m)
GOOD = (1.0, 0.5)  # a pose within (1 deg, 0.5 m) of the truth is "good"


def perturb(pose: Pose, deg: float, metres: float, rng: np.random.Generator) -> Pose:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    rot = cv2.Rodrigues(axis * np.radians(deg))[0]
    move = rng.normal(size=3)
    move /= np.linalg.norm(move)
    return Pose.from_centre(rot @ pose.rotation, pose.centre + metres * move)


def _camera(w, h, fx, fy, cx, cy):
    import pycolmap

    return pycolmap.Camera(model="PINHOLE", width=int(w), height=int(h), params=[fx, fy, cx, cy])


# --------------------------------------------------------------------------- timing


def timing(scene_dir: Path) -> dict:
    src = SceneLayout(scene_dir)
    with tempfile.TemporaryDirectory() as tmp:
        dst = SceneLayout(Path(tmp) / src.name)
        dst.dir.mkdir()
        for name in ("images", "manifests"):
            (dst.dir / name).symlink_to((src.dir / name).resolve())
        shutil.copytree(src.enu_model_dir, dst.enu_model_dir)
        dst.registration.parent.mkdir(parents=True)
        shutil.copy(src.registration, dst.registration)
        if src.alignment.exists():
            shutil.copy(src.alignment, dst.alignment)
        t0 = time.perf_counter()
        summary = validate_poses(dst, config=ValidateConfig(renderer="sparse"))
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        again = validate_poses(dst, config=ValidateConfig(renderer="sparse"))
        rerun = time.perf_counter() - t0
    return {
        "what": "validate_poses on a private copy of a built demo scene, sparse renderer",
        "scene_dir": str(scene_dir),
        "seconds_first_run": round(first, 2),
        "seconds_rerun_all_reused": round(rerun, 2),
        "reused_on_rerun": again["reused"],
        "images": summary["images"],
        "historic": summary["historic"],
        "contemporary": summary["contemporary"],
        "target_seconds": 60,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
    }


# --------------------------------------------------------------------------- trust study inputs


def truth_from_model(layout: SceneLayout, truth: pd.DataFrame) -> tuple[Sim3, dict]:
    """Sim3 taking the scene's model_enu onto the exact demo ENU frame, fitted on contemporary camera centres.

    The scene's own GPS alignment is off by metres (phone-grade GPS); perturbing true poses against points in
    that frame would test the alignment, not the diagnostics. Returns the Sim3 and its residuals (m).
    """

    rec = load_model(layout)
    t = truth.set_index("image_id")
    model_c, true_c = [], []
    for img in rec.images.values():
        stem = Path(img.name).stem
        if img.has_pose and stem in t.index:
            r = t.loc[stem]
            model_c.append(np.asarray(img.projection_center()))
            true_c.append(Pose.from_qt([r.qw, r.qx, r.qy, r.qz], [r.tx, r.ty, r.tz]).centre)
    model_c, true_c = np.array(model_c), np.array(true_c)
    sim = umeyama(model_c, true_c)
    res = np.linalg.norm(sim.apply(model_c) - true_c, axis=1)
    gps = np.linalg.norm(model_c - true_c, axis=1)
    return sim, {
        "cameras": len(res),
        "residual_m_median": float(np.median(res)),
        "residual_m_max": float(res.max()),
        "scene_gps_alignment_error_m_median": float(np.median(gps)),
    }


def built_inputs(scene_dir: Path, max_images: int):
    layout = SceneLayout(scene_dir)
    xyz, rgb = load_points(layout.enu_model_dir)
    truth = pd.read_parquet(layout.truth_cameras)
    sim, fit = truth_from_model(layout, truth)
    xyz = sim.apply(xyz)
    manifest = pd.read_parquet(layout.manifest("historic"))
    paths = dict(zip(manifest["image_id"], manifest["path"], strict=True))
    # validate-poses only ever sees registered images: study those (at their true, not registered, pose)
    reg = pd.read_parquet(layout.registration)
    registered = set(reg.loc[reg["status"] == "registered", "image_id"])
    hist = truth[(truth["role"] == "historic") & truth["image_id"].isin(paths) & truth["image_id"].isin(registered)]
    if "sees_landmark" in hist:
        hist = hist[hist["sees_landmark"].astype(bool)]
    hist = hist.sort_values("image_id").head(max_images)
    queries = []
    for r in hist.itertuples():
        pose = Pose.from_qt([r.qw, r.qx, r.qy, r.qz], [r.tx, r.ty, r.tz])
        image = read_rgb(layout.abs(paths[r.image_id]))
        queries.append((r.image_id, pose, _camera(r.width, r.height, r.fx, r.fy, r.cx, r.cy), image))
    src = (
        f"built scene {scene_dir}: its SfM points mapped onto the exact demo frame by a Sim3 fitted on "
        f"{fit['cameras']} contemporary camera centres (residual median {fit['residual_m_median']:.3f} m, "
        f"max {fit['residual_m_max']:.3f} m; the scene's own GPS alignment is off by a median "
        f"{fit['scene_gps_alignment_error_m_median']:.2f} m), queries = its historic images at the demo truth"
    )
    return xyz, rgb, queries, src


def generator_inputs(max_images: int, seed: int = 0):
    from histscene.demo.render import render_view
    from histscene.demo.world import build_scene

    scene = build_scene(seed)
    w, h, f = 640, 480, 560.0
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    rng = np.random.default_rng(seed)
    xyz, rgb = [], []
    for k in range(24):  # contemporary ring: the "SfM" points are back-projected pixels of these views
        a = 2 * np.pi * k / 24
        r = 28 + 10 * (k % 3)
        pose = look_at_cam_from_world([r * np.cos(a), r * np.sin(a), 1.6], [0, 0, 8.0])
        out = render_view(scene, pose, K, w, h)
        jj, ii = np.nonzero(np.isfinite(out["depth"]))
        pick = rng.choice(len(jj), min(4000, len(jj)), replace=False)
        jj, ii = jj[pick], ii[pick]
        z = out["depth"][jj, ii]
        cam = np.stack([(ii + 0.5 - K[0, 2]) / f * z, (jj + 0.5 - K[1, 2]) / f * z, z], 1)
        xyz.append((cam - pose.translation) @ pose.rotation)  # R^T (x - t)
        rgb.append(out["rgb"][jj, ii])
    queries = []
    for k in range(max_images):
        a = -np.pi / 2 + rng.uniform(-1.0, 1.0) + (np.pi if k % 2 else 0.0)
        r = rng.uniform(30, 45)
        pose = look_at_cam_from_world([r * np.cos(a), r * np.sin(a), 1.7], [0, 0, rng.uniform(6, 10)])
        img = render_view(scene, pose, K, w, h, epoch="historic")["rgb"]
        grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255
        grey = np.clip(0.25 + 0.6 * grey + rng.normal(0, 0.03, grey.shape), 0, 1)  # faded, grainy print
        g8 = (grey * 255).astype(np.uint8)
        queries.append((f"gen-h{k:03d}", pose, _camera(w, h, f, f, w / 2, h / 2), np.stack([g8] * 3, -1)))
    src = "demo generator directly (ideal back-projected points, grey historic-epoch renders)"
    return np.concatenate(xyz), np.concatenate(rgb), queries, src


# --------------------------------------------------------------------------- trust study


def trust(xyz, rgb, queries, source: str, seeds: int, cfg: ValidateConfig | None = None):
    renderer = SparseRenderer(xyz, rgb)
    cfg = cfg or ValidateConfig(renderer="sparse")
    settings = [(d, 0.0) for d in ROT_DEG] + [(0.0, m) for m in TRANS_M] + BOTH
    rows = []
    t0 = time.perf_counter()
    for image_id, pose, camera, image in queries:
        for deg, metres in settings:
            for s in range(seeds if (deg, metres) != (0.0, 0.0) else 1):
                rng = np.random.default_rng(hash((image_id, deg, metres, s)) % (2**32))
                p = perturb(pose, deg, metres, rng)
                q = Query(image_id=image_id, role="historic", path=None, pose=p, camera=camera)
                row = check_image(q, image, renderer, xyz, cfg)
                row.pop("_arrays")
                decision, _ = prescreen(row, cfg.prescreen)
                rows.append(row | {"image_id": image_id, "rot_err_deg": deg, "trans_err_m": metres, "seed": s,
                                   "prescreen": decision})  # fmt: skip
        print(f"  {image_id}: done ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    table = pd.DataFrame(rows)
    table["good"] = (table["rot_err_deg"] <= GOOD[0]) & (table["trans_err_m"] <= GOOD[1])
    acc = table["prescreen"] == "accept"
    tp = int((acc & table["good"]).sum())
    summary = {
        "source": source,
        "renderer": "sparse",
        "good_pose": {"max_rotation_deg": GOOD[0], "max_centre_shift_m": GOOD[1]},
        "images": len(queries),
        "checks": len(table),
        "prescreen_thresholds": PrescreenConfig().__dict__,
        "prescreen": {
            "accepted": int(acc.sum()),
            "precision": tp / int(acc.sum()) if acc.any() else None,  # None: nothing accepted
            "recall": tp / int(table["good"].sum()) if table["good"].any() else None,
            "accept_rate_at_true_pose": float(acc[(table["rot_err_deg"] == 0) & (table["trans_err_m"] == 0)].mean()),
        },
        "auc_good_vs_bad": {m: _auc(table[m], table["good"]) for m in ("grad_ncc", "edge_f1", "ssim_grey")},
        "median_by_setting": _medians(table),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    return table, summary


def _auc(score: pd.Series, good: pd.Series) -> float | None:
    """ROC AUC (Mann-Whitney) of a diagnostic at telling good poses from bad; NaN scores count as worst."""
    s = score.fillna(-np.inf).to_numpy()
    pos, neg = s[good.to_numpy()], s[~good.to_numpy()]
    if not len(pos) or not len(neg):
        return None
    greater = (pos[:, None] > neg[None]).mean()
    ties = (pos[:, None] == neg[None]).mean()
    return float(greater + 0.5 * ties)


def _medians(table: pd.DataFrame) -> list[dict]:
    out = []
    for (deg, m), g in table.groupby(["rot_err_deg", "trans_err_m"]):
        out.append({"rot_err_deg": deg, "trans_err_m": m, "n": len(g),
                    **{k: float(g[k].median()) for k in ("grad_ncc", "edge_f1", "ssim_grey")},
                    "accept_rate": float((g["prescreen"] == "accept").mean())})  # fmt: skip
    return out


def plot(table: pd.DataFrame, summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = [("grad_ncc", "gradient NCC"), ("edge_f1", "Edge F1"), ("ssim_grey", "grey SSIM")]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, (col, other, label) in zip(
        axes, [("rot_err_deg", "trans_err_m", "rotation error (deg)"), ("trans_err_m", "rot_err_deg",
                                                                        "camera-centre shift (m, ENU)")], strict=True
    ):  # fmt: skip
        sub = table[table[other] == 0]
        for m, name in metrics:
            g = sub.groupby(col)[m]
            x = np.array(sorted(sub[col].unique()))
            med, lo, hi = g.median().reindex(x), g.quantile(0.25).reindex(x), g.quantile(0.75).reindex(x)
            xp = np.where(x == 0, x[x > 0].min() / 2 if (x > 0).any() else 1, x)  # log axis: put 0 left
            ax.plot(xp, med, marker="o", label=name)
            ax.fill_between(xp, lo, hi, alpha=0.2)
        thr = GOOD[0] if col == "rot_err_deg" else GOOD[1]
        ax.axvline(thr, color="k", ls=":", lw=1)
        ax.set_xscale("log")
        ax.set_xlabel(label + " (leftmost point: true pose)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("diagnostic (median, IQR band)")
    axes[0].legend()
    p = summary["prescreen"]
    fig.suptitle(
        f"Diagnostics vs pose error, sparse renderer, {summary['images']} demo historic images. "
        f"Pre-screen precision {p['precision']:.2f}, recall {p['recall']:.2f} at (1 deg, 0.5 m)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene-dir", default="histscene-data/demo", help="a built demo scene folder")
    ap.add_argument("--generator", action="store_true", help="use the demo generator even if a scene is built")
    ap.add_argument("--images", type=int, default=10, help="historic images in the trust study")
    ap.add_argument("--seeds", type=int, default=2, help="random perturbation directions per setting")
    ap.add_argument("--skip-timing", action="store_true")
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args(argv)
    out = Path(args.out)
    scene_dir = Path(args.scene_dir)
    built = (scene_dir / "alignment.json").exists() and SceneLayout(scene_dir).registration.exists()
    if built and not args.skip_timing:
        t = timing(scene_dir)
        write_json(out / "validate_timing.json", t)
        print(json.dumps(t, indent=2))
    elif not built:
        print(f"{scene_dir}: not a built scene; timing skipped", file=sys.stderr)
    use_built = built and not args.generator and SceneLayout(scene_dir).truth_cameras.exists()
    if use_built and not json.loads((scene_dir / "alignment.json").read_text()).get("metric"):
        # demo truth is in ENU metres; a non-metric scene's model is not, so the two cannot be compared
        print(f"{scene_dir}: non-metric scene; trust study uses the demo generator instead", file=sys.stderr)
        use_built = False
    inputs = built_inputs(scene_dir, args.images) if use_built else generator_inputs(args.images)
    table, summary = trust(*inputs, seeds=args.seeds)
    out.mkdir(parents=True, exist_ok=True)
    stem = "validate_trust" if use_built else "validate_trust_generator"
    table.to_csv(out / f"{stem}.csv", index=False, float_format="%.4f")
    write_json(out / f"{stem}.json", summary)
    plot(table, summary, out / f"{stem}.png")
    print(json.dumps({k: v for k, v in summary.items() if k != "median_by_setting"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
