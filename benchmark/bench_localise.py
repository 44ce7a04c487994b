"""Benchmark the ray-query localiser on a built demo scene, and the cost of its no-roll assumption.

Trains the localiser (``--preset``, backbone ``--backbone`` from the features registry) on the posed
contemporary frames except every 8th (held out), then localises (a) the held-out frames, against their SfM
poses (the frame it was trained in), and (b) the historic test queries, against the demo's exact truth
(``gt/test-exact.json``, true ENU). The scene must be built with a neural scene; without one it is built
here (``histscene build`` + ``histscene neural --preset <neural preset>``).

The rotation assumes no roll and the scene centred in view (histscene.localise.pose). Measured per query:
- ``true_roll_deg``: the angle between the true rotation and the no-roll rotation with the true optical axis
  and true gravity (ENU -z): what the assumption costs at best (the demo's cameras are built without roll);
- ``no_roll_from_true_axis_deg``: the same with the training cameras' down vector (what the solver uses);
- ``oracle_*``: the pose from the *target* scores of the true centre (a perfect scorer): the centre error
  and the optical-axis error of the mean ray (the "centred in view" assumption), and its rotation error.
``--query-context layout`` trains with the layout context on every query (histscene.localise.config). Writes
``benchmark/results/localise_<scene>_<preset>_<backbone>[_layout<g>].json``.

    nice -n 10 python benchmark/bench_localise.py --scene demo --root /tmp/hs-neural-build --preset cpu
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from histscene.data import Scene
from histscene.evaluation.metrics import rotation_errors_deg, score_errors
from histscene.geometry import Pose
from histscene.layout import SceneLayout, read_json, write_json
from histscene.localise import get_preset, no_roll_rotation, pose_from_rays, ray_target, token_grids
from histscene.localise.scene import scorer, train_scene_localiser

RESULTS = Path(__file__).parent / "results"
GRAVITY_DOWN = np.array([0.0, 0.0, -1.0])  # ENU


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def _ensure_built(scene: str, root: str, neural_preset: str) -> None:
    layout = SceneLayout.of(scene, root)
    if not layout.splits.exists():
        from histscene.build.run import build_scene

        build_scene(scene, root=root)
    if not layout.ray_cache.exists():
        from histscene.neural import build_neural_scene

        build_neural_scene(layout, neural_preset, progress=False)


def evaluate_queries(scene, sc, queries, truths: dict[str, Pose], backbone: str, lam: float) -> dict:
    """Localise ``queries`` (SceneImage) and compare with ``truths`` (image id -> cam_from_world)."""
    tokens, _ = token_grids(scene, queries, backbone)
    rows, t_err, r_err = [], [], []
    down = sc.trained.down
    k = tokens.shape[1] * tokens.shape[2]
    o = torch.as_tensor(sc.origins, dtype=torch.float64)
    u = torch.as_tensor(sc.directions, dtype=torch.float64)
    for q, tok in zip(queries, tokens, strict=True):
        true = truths[q.image_id]
        t0 = time.perf_counter()
        res = sc.localise(tok)
        runtime = time.perf_counter() - t0
        f_true = true.optical_axis
        r_gravity = no_roll_rotation(f_true, GRAVITY_DOWN)
        r_down = no_roll_rotation(f_true, down)
        target = ray_target(torch.as_tensor(true.centre[None]), o, u, lam, k)[0].numpy()
        oracle = pose_from_rays(sc.origins, sc.directions, target, down, k=sc.trained.cfg.top_k)
        row = {
            "image_id": q.image_id,
            "runtime_s": runtime,  # scoring + pose, tokens excluded (cached)
            "true_roll_deg": float(rotation_errors_deg(true.rotation[None], r_gravity[None])[0]),
            "no_roll_from_true_axis_deg": float(rotation_errors_deg(true.rotation[None], r_down[None])[0]),
            "oracle_centre_error_m": float(np.linalg.norm(oracle.pose.centre - true.centre)) if oracle.pose else None,
            "oracle_axis_error_deg": _angle(oracle.pose.optical_axis, f_true) if oracle.pose else None,
            "oracle_rotation_error_deg": float(rotation_errors_deg(true.rotation[None], oracle.pose.rotation[None])[0])
            if oracle.pose
            else None,
        }
        if res.pose is None:
            row["failure"] = res.reason
            t_err.append(np.nan)
            r_err.append(np.nan)
        else:
            t_err.append(float(np.linalg.norm(res.pose.centre - true.centre)))
            r_err.append(float(rotation_errors_deg(true.rotation[None], res.pose.rotation[None])[0]))
            row.update(
                translation_error_m=t_err[-1],
                rotation_error_deg=r_err[-1],
                axis_error_deg=_angle(res.pose.optical_axis, f_true),
                # the rotation error left if the axis were right: what the no-roll construction adds
                rotation_error_if_axis_true_deg=row["no_roll_from_true_axis_deg"],
            )
        rows.append(row)

    def stat(key):
        v = np.array([r[key] for r in rows if r.get(key) is not None], float)
        return {"median": float(np.median(v)), "mean": float(np.mean(v)), "max": float(np.max(v))} if len(v) else None

    return {
        "count": len(rows),
        "scores": score_errors(np.array(t_err), np.array(r_err)),  # MTE (m), MAE (deg), medians, recalls
        "runtime_s_per_query": stat("runtime_s"),
        "axis_error_deg": stat("axis_error_deg"),
        "true_roll_deg": stat("true_roll_deg"),
        "no_roll_from_true_axis_deg": stat("no_roll_from_true_axis_deg"),
        "oracle_centre_error_m": stat("oracle_centre_error_m"),
        "oracle_axis_error_deg": stat("oracle_axis_error_deg"),
        "oracle_rotation_error_deg": stat("oracle_rotation_error_deg"),
        "per_query": rows,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="demo")
    ap.add_argument("--root", default="/tmp/hs-neural-build")
    ap.add_argument("--preset", default="cpu", help="localiser preset (tiny, cpu, full)")
    ap.add_argument("--neural-preset", default="cpu", help="neural preset, when the scene has no ray cache yet")
    ap.add_argument("--backbone", default="classical-patch", help="patch backbone (histscene.features registry)")
    ap.add_argument("--steps", type=int, help="override the preset's step count")
    ap.add_argument("--query-context", help="override the preset's query_context (none, layout)")
    ap.add_argument("--context-grid", type=int, help="override the preset's context_grid (with layout)")
    ap.add_argument("--threads", type=int, help="torch CPU threads (1 on a machine shared with other jobs)")
    ap.add_argument("--device", help="torch device (default: CUDA when available)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    _ensure_built(args.scene, args.root, args.neural_preset)
    scene = Scene.open(args.scene, args.root, split="test-exact", reveal_test_poses=True)
    cfg = dataclasses.replace(get_preset(args.preset), name=f"{args.preset}-bench-holdout8", device=args.device)
    if args.steps:
        cfg = dataclasses.replace(cfg, steps=args.steps)
    if args.query_context:
        cfg = dataclasses.replace(cfg, query_context=args.query_context)
    if args.context_grid:
        cfg = dataclasses.replace(cfg, context_grid=args.context_grid)
    if cfg.query_context != "none":  # its own checkpoint, beside the plain one
        cfg = dataclasses.replace(cfg, name=f"{cfg.name}-{cfg.query_context}{cfg.context_grid}")
    posed = sorted((f for f in scene.contemporary if f.cam_from_world is not None), key=lambda f: f.image_id)
    held = posed[7::8]
    train = [f for f in posed if f not in held]
    load_start = os.getloadavg()[0]
    t0 = time.perf_counter()
    trained, summary = train_scene_localiser(scene, cfg, backbone=args.backbone, frames=train, overwrite=True)
    train_wall = time.perf_counter() - t0
    sc = scorer(scene, trained)
    contemporary = evaluate_queries(
        scene, sc, held, {f.image_id: f.cam_from_world for f in held}, args.backbone, trained.lambda_m
    )
    historic = evaluate_queries(
        scene, sc, scene.test, {q.image_id: q.cam_from_world for q in scene.test}, args.backbone, trained.lambda_m
    )
    neural = read_json(scene.layout.neural_report) if scene.layout.neural_report.exists() else {}
    out = {
        "scene": args.scene,
        "localiser_preset": args.preset,
        "config": dataclasses.asdict(cfg),
        "backbone": summary["backbone"],
        "neural_preset": neural.get("preset"),
        "ray_cache_rays": len(sc.origins),
        "lambda_m": trained.lambda_m,
        "down_enu": trained.down.tolist(),
        "down_error_deg": _angle(trained.down, GRAVITY_DOWN),  # training cameras' down vs true gravity
        "train_frames": len(train),
        "train_seconds": summary["train_seconds"],
        "train_wall_seconds_incl_tokens": train_wall,
        "loss_first": summary["loss_first"],
        "loss_last": summary["loss_last"],
        "loss_over_uniform_last": summary["loss_over_uniform_last"],  # 1: the scores ignore the image
        "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, torch {torch.get_num_threads()} thread(s), "
        f"load average {load_start:.1f} at the start and {os.getloadavg()[0]:.1f} at the end",
        "heldout_contemporary_vs_sfm_pose": contemporary,
        "historic_test_vs_exact_truth": historic,
        "frame": "scene ENU metres; rotations cam_from_world; errors: centre distance (m), geodesic angle (deg)",
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    context = "" if cfg.query_context == "none" else f"_{cfg.query_context}{cfg.context_grid}"
    path = RESULTS / f"localise_{args.scene}_{args.preset}_{args.backbone}{context}.json"
    write_json(path, out)
    short = {k: v for k, v in out.items() if k not in ("config", "heldout_contemporary_vs_sfm_pose",
                                                        "historic_test_vs_exact_truth")}  # fmt: skip
    for name in ("heldout_contemporary_vs_sfm_pose", "historic_test_vs_exact_truth"):
        short[name] = {k: v for k, v in out[name].items() if k != "per_query"}
    import json

    print(json.dumps(short, indent=1, default=str))
    print(f"-> {path}")


if __name__ == "__main__":
    main()
