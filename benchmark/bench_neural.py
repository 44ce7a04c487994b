"""Benchmark the neural scene: held-out PSNR vs training minutes, peak memory, render time, ray-cache checks.

Scene: ``--scene synthetic`` (histscene.neural.synthetic, exact geometry) or a demo scene (``demo``,
``demo-tiny``), which is built first by the real ``histscene build`` pipeline under ``--root`` (SfM model,
GPS alignment; stages already done are skipped) so the neural scene is measured as a user gets it;
``--truth-cameras`` instead writes the demo's exact cameras as the ENU model (the neural scene apart from SfM
error). On the demo the truth geometry in ``layout.truth_scene`` is used for the checks. Writes
``benchmark/results/neural_<scene>_<preset>.json`` and a PSNR-vs-minutes plot beside it.

    nice -n 10 python benchmark/bench_neural.py --scene synthetic --preset cpu
    nice -n 10 python benchmark/bench_neural.py --scene demo --preset cpu --root /tmp/hs-neural-build
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import resource
import time
from pathlib import Path

import numpy as np

from histscene.geometry import look_at_cam_from_world, quat_wxyz_to_matrix
from histscene.layout import SceneLayout, write_json
from histscene.neural import build_neural_scene, load_ray_cache, load_renderer
from histscene.neural.config import get_preset

RESULTS = Path(__file__).parent / "results"


def truth_geometry(scene: str, layout: SceneLayout):
    """(distance(points), normal(points), extent_m, near_edge(points) or None) of the scene's exact surfaces.

    ``near_edge`` (demo only): whether another face of a different orientation lies within 0.15 m of the
    nearest one (``demo.scene.near_an_edge``)."""
    if scene == "synthetic":
        from histscene.neural import synthetic

        ext = float((synthetic.BOXES[1:, 1] - synthetic.BOXES[1:, 0]).max())
        return synthetic.surface_distance, synthetic.surface_normal, ext, None
    from histscene.demo.scene import load_scene, near_an_edge, point_surface_distance, surface_normal_at

    demo = load_scene(layout.truth_scene)
    corners = np.array([c for p in demo.primitives if p.landmark and p.shape == "box" for c in (p.lo, p.hi)])
    ext = float((corners.max(0) - corners.min(0)).max()) if len(corners) else None  # the monument's extent
    return (
        (lambda p: point_surface_distance(demo, p)),
        (lambda p: surface_normal_at(demo, p)),
        ext,
        (lambda p: near_an_edge(demo, p, margin_m=0.15)),
    )


def true_depth_fn(scene: str, layout: SceneLayout):
    """(pose, K, w, h) -> exact z-depth (H, W) metres (inf: sky)."""
    if scene == "synthetic":
        from histscene.neural import synthetic

        return lambda pose, K, w, h: synthetic.render(pose, K, w, h)[1]
    from histscene.demo.render import render_view
    from histscene.demo.scene import load_scene

    demo = load_scene(layout.truth_scene)
    return lambda pose, K, w, h: render_view(demo, pose, K, w, h, with_rgb=False)["depth"]


def heldout_depth_error(layout: SceneLayout, cfg, depth_fn) -> dict:
    """Rendered vs true z-depth on the held-out views (pixels with opacity > 0.5 and a true surface), metres."""
    from histscene.io import load_model as load_sfm_model
    from histscene.neural.data import load_scene
    from histscene.neural.render import load_model
    from histscene.neural.train import render_view

    data = load_scene(layout, cfg)
    model, _ = load_model(layout)
    rec = load_sfm_model(layout)
    by_name = {im.name: im for im in rec.images.values()}
    errs, rels, covered = [], [], []
    for v in data.test:
        cam = rec.cameras[by_name[v.name].camera_id]
        h, w = v.shape
        K = cam.calibration_matrix() * np.array([[w / cam.width], [h / cam.height], [1.0]])
        out = render_view(model, v, model.box_min.device)
        td = depth_fn(v.pose, K, w, h)
        sel = (out["opacity"] > 0.5) & np.isfinite(td) & np.isfinite(out["depth"])
        covered.append(float(sel.mean()))
        errs.append(np.abs(out["depth"][sel] - td[sel]))
        rels.append(np.abs(out["depth"][sel] - td[sel]) / td[sel])
    e, r = np.concatenate(errs), np.concatenate(rels)
    return {
        "median_abs_error_m": float(np.median(e)) if len(e) else None,
        "median_rel_error": float(np.median(r)) if len(r) else None,
        "share_pixels_scored": float(np.mean(covered)),
    }


def write_demo_truth_model(layout: SceneLayout, preset: str, num_points: int = 3000, seed: int = 0) -> None:
    """Render the demo (contemporary images) and write its *exact* cameras as the ENU model.

    A stand-in for reconstruct + align, so the neural scene is measured apart from SfM error: poses and
    intrinsics from ``layout.truth_cameras``, sparse points sampled uniformly by area on the true faces.
    """
    import pandas as pd
    import pycolmap

    from histscene.demo.generate import generate
    from histscene.demo.scene import load_scene

    rows = generate(layout=layout, origin=(46.5197, 6.6323, 495.0), preset_name=preset, roles=("contemporary",))
    truth = pd.read_parquet(layout.truth_cameras)
    truth = truth[truth.role == "contemporary"].set_index("image_id").sort_index()  # order fixes the points
    demo = load_scene(layout.truth_scene)
    rec = pycolmap.Reconstruction()
    for i, row in enumerate(rows[rows.role == "contemporary"].itertuples(), start=1):
        t = truth.loc[row.image_id]
        cam = pycolmap.Camera(
            camera_id=i, model="PINHOLE", width=int(t.width), height=int(t.height), params=[t.fx, t.fy, t.cx, t.cy]
        )
        rec.add_camera_with_trivial_rig(cam)
        rigid = pycolmap.Rigid3d(
            pycolmap.Rotation3d(quat_wxyz_to_matrix([t.qw, t.qx, t.qy, t.qz])), np.array([t.tx, t.ty, t.tz])
        )
        # model image names are paths relative to the scene folder, as the reconstruct stage writes them
        rec.add_image_with_trivial_frame(pycolmap.Image(image_id=i, name=row.path, camera_id=i), rigid)
    # SfM-like sparse points: random pixels of every camera back-projected with the true depth, kept within
    # 60 m of the camera (far texture rarely triangulates)
    from histscene.demo.render import render_view
    from histscene.geometry import Pose

    rng = np.random.default_rng(seed)
    per = max(1, num_points // max(1, len(truth)))
    for t in truth.itertuples():
        pose = Pose.from_qt([t.qw, t.qx, t.qy, t.qz], [t.tx, t.ty, t.tz])
        w, h = int(t.width) // 4, int(t.height) // 4
        K = np.array([[t.fx / 4, 0, t.cx / 4], [0, t.fy / 4, t.cy / 4], [0, 0, 1]])
        depth = render_view(demo, pose, K, w, h, with_rgb=False)["depth"]
        v, u = np.nonzero(np.isfinite(depth) & (depth < 60))
        pick = rng.choice(len(u), size=min(per, len(u)), replace=False)
        pix = np.stack([u[pick] + 0.5, v[pick] + 0.5, np.ones(len(pick))], 1)
        cam_pts = (pix @ np.linalg.inv(K).T) * depth[v[pick], u[pick], None]
        for x in (cam_pts - pose.translation) @ pose.rotation:
            rec.add_point3D(x, pycolmap.Track(), np.array([128, 128, 128], np.uint8))
    layout.enu_model_dir.mkdir(parents=True, exist_ok=True)
    rec.write(str(layout.enu_model_dir))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="synthetic")
    ap.add_argument("--root", default="/tmp/histscene-bench")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--images", type=int, default=48, help="synthetic scene: number of contemporary images")
    ap.add_argument("--steps", type=int, help="override the preset's step count (schedule steps beyond it dropped)")
    ap.add_argument(
        "--reuse",
        action="store_true",
        help="keep the scene and a finished checkpoint of this preset (rebuild only the ray cache if its "
        "settings changed); training figures then come from that checkpoint's report",
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a preset field (VALUE as JSON, else a string), e.g. --set space=contracted",
    )
    ap.add_argument("--tag", help="suffix of the results files (an A/B run beside the preset's own)")
    ap.add_argument(
        "--truth-cameras",
        action="store_true",
        help="demo: the exact cameras as the ENU model instead of a real `histscene build` (no SfM error)",
    )
    args = ap.parse_args()
    cfg = get_preset(args.preset)
    for item in args.set:
        key, _, value = item.partition("=")
        if key not in {f.name for f in dataclasses.fields(cfg)}:
            ap.error(f"--set {item}: {key!r} is not a TensorfConfig field")
        with contextlib.suppress(json.JSONDecodeError):  # not JSON: the string itself
            value = json.loads(value)
        cfg = dataclasses.replace(cfg, **{key: tuple(value) if isinstance(value, list) else value})
    if args.steps:
        cfg = dataclasses.replace(
            cfg,
            steps=args.steps,
            upsample_steps=tuple(s for s in cfg.upsample_steps if s < args.steps),
            alpha_mask_steps=tuple(s for s in cfg.alpha_mask_steps if s < args.steps),
        )
    layout = SceneLayout.of(args.scene, args.root)
    build_s = None
    if args.reuse:
        pass
    elif args.scene == "synthetic":
        from histscene.neural import synthetic

        synthetic.write_scene(layout, num_images=args.images, width=320, height=240, num_points=800)
    elif args.scene.startswith("demo") and args.truth_cameras:
        write_demo_truth_model(layout, "tiny" if args.scene == "demo-tiny" else "default")
    elif args.scene.startswith("demo"):
        from histscene.build.run import build_scene

        t0 = time.perf_counter()
        build_scene(args.scene, root=args.root)  # what `histscene build <scene> --root <root>` runs
        build_s = time.perf_counter() - t0
    model_from = (
        "synthetic exact cameras"
        if args.scene == "synthetic"
        else "demo exact cameras (--truth-cameras)"
        if args.truth_cameras
        else "histscene build (SfM + GPS alignment)"
    )
    load_start = os.getloadavg()[0]
    t0 = time.perf_counter()
    summary = build_neural_scene(layout, cfg, overwrite=not args.reuse, progress=False)
    wall = time.perf_counter() - t0
    report = json.loads(layout.neural_report.read_text())
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    renderer = load_renderer(layout)
    box_min, box_max = np.array(report["box_enu_m"]["min"]), np.array(report["box_enu_m"]["max"])
    centre = (box_min + box_max) / 2
    extent = float(np.linalg.norm(box_max - box_min))
    pose = look_at_cam_from_world(centre + np.array([0.6 * extent, 0, 0.05 * extent]), centre)
    K = np.array([[256.0, 0, 128], [0, 256.0, 128], [0, 0, 1]])
    times = []
    for _ in range(2):
        t = time.perf_counter()
        renderer.render(pose, K, 256, 256)
        times.append(time.perf_counter() - t)

    dist_fn, normal_fn, scene_extent, edge_fn = truth_geometry(args.scene, layout)
    cache = load_ray_cache(layout)
    if scene_extent is None:
        scene_extent = float((box_max - box_min).max())
    d = dist_fn(cache.points.astype(float))
    true_n = normal_fn(cache.points.astype(float))
    ang = np.degrees(np.arccos(np.clip((cache.normals * true_n).sum(1), -1, 1)))
    n_rep = cache.normals[cache.point_index]
    hemi = (n_rep * cache.directions).sum(1)

    load_end, busy = os.getloadavg()[0], (os.cpu_count() or 1) + 0.5  # this run itself loads every core
    depth_err = heldout_depth_error(layout, cfg, true_depth_fn(args.scene, layout))
    out = {
        "heldout_depth": depth_err,
        # True: the training figures (and the peak RSS) come from an earlier run's checkpoint
        "reused_checkpoint": summary.get("status") == "skipped",
        "scene": args.scene,
        "enu_model_from": model_from,  # where the neural scene's cameras came from
        # wall time of this run's `histscene build` (stages done before are skipped: see the stage markers)
        "build_wall_s": build_s,
        "build_stage_seconds": {
            m.name.removesuffix(".done.json"): json.loads(m.read_text()).get("seconds")
            for m in sorted(layout.stages_dir.glob("*.done.json"))
        },
        "preset": args.preset,
        "steps": cfg.steps,
        "machine": f"{platform.machine()} {platform.processor()}, {os.cpu_count()} CPU cores, load average "
        f"{load_start:.1f} at the start and {load_end:.1f} at the end"
        + (" (other jobs shared the cores: timings are pessimistic)" if max(load_start, load_end) > busy else ""),
        "overrides": args.set,  # preset fields changed with --set
        "space": cfg.space,
        "box_mode": cfg.box_mode,
        "background": cfg.background,
        "box_enu_m": report["box_enu_m"],
        "resolution_voxels": report["resolution_voxels"],
        "heldout_images": report["num_heldout_images"],  # the final PSNR/SSIM: all of them
        "curve_images": min(cfg.eval_max_images, report["num_heldout_images"]),  # the curve: the first few
        "heldout_psnr_db": report["heldout"]["psnr_db"],
        "heldout_ssim": report["heldout"]["ssim"],
        # after fitting each held-out photo's per-channel gain (exposure / white balance; 3 numbers per image)
        "heldout_psnr_gain_fitted_db": report["heldout"].get("psnr_gain_fitted_db"),
        "train_minutes": report["train_minutes"],
        "wall_minutes_incl_eval_and_cache": wall / 60,
        "peak_rss_mib": peak_mib,
        "render_s_per_256x256": min(times),
        "curve": report["curve"],
        "ray_cache": {
            "num_points": len(cache.points),
            # points left after replacing those with an ill-defined normal by copies of others
            "distinct_points": int(len(np.unique(cache.points, axis=0))),
            "normal_replaced_share": cache.params.get("normal_replaced_share"),
            "scene_extent_m": scene_extent,  # synthetic: largest block side; demo: the monument
            "share_within_2pct_extent": float(np.mean(d <= 0.02 * scene_extent)),
            "box_largest_side_m": float((box_max - box_min).max()),
            "share_within_2pct_box_side": float(np.mean(d <= 0.02 * float((box_max - box_min).max()))),
            "median_surface_distance_m": float(np.median(d)),
            "median_normal_error_deg": float(np.median(ang)),
            # demo: split by whether another face of a different orientation lies within 0.15 m of the nearest
            # one (edges, corners, overlapping primitives: the "true normal" is ambiguous there); the
            # headline above counts every point
            **(
                {
                    "share_points_near_an_edge": float(np.mean(edge := edge_fn(cache.points.astype(float)))),
                    "median_normal_error_deg_near_edges": float(np.median(ang[edge])) if edge.any() else None,
                    "median_normal_error_deg_elsewhere": float(np.median(ang[~edge])) if (~edge).any() else None,
                }
                if edge_fn
                else {}
            ),
            "min_u_dot_n": float(hemi.min()),
            "all_rays_in_hemisphere": bool((hemi > 0).all()),
        },
        "summary": summary,
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    stem = f"neural_{args.scene}_{args.preset}{'_' + args.tag if args.tag else ''}"
    write_json(RESULTS / f"{stem}.json", out)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([c["train_minutes"] for c in report["curve"]], [c["heldout_psnr_db"] for c in report["curve"]], "o-")
    ax.axhline(26, ls="--", c="grey", label="target 26 dB")
    ax.set_xlabel("training time (min, 2 shared CPU cores)")
    ax.set_ylabel("held-out PSNR (dB)")
    ax.set_title(f"TensoRF '{args.preset}' on {args.scene}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(RESULTS / f"{stem}.png", dpi=120)
    print(json.dumps({k: v for k, v in out.items() if k != "curve"}, indent=2))


if __name__ == "__main__":
    main()
