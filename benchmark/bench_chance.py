"""Where the localiser rows stand against chance on the demo: how far from the landmark their centres fall, and
round which side of it.

    python benchmark/bench_chance.py --scene demo --root ROOT --rows no_adaptation histrenerf \
        [--tag efficientnet-lite0]

reads ``<scene>/predictions/<row>.json`` of each row (run by ``histscene baseline publish`` or
``benchmark/bench_pixel_rows.py``; ``mean_pose`` is run here when its file is missing) and scores them against
the exact truth (``gt/test-exact.json``). Per row: MTE (m) and MAE (°), mean_pose's MTE over the queries the row
localised, and two parts of the centre error, measured about the posed contemporary cameras' mean centre ``m``
(scene ENU, metres; the middle of the scene):

- *radius*: the mean horizontal distance of the predicted centres from ``m`` (the truth's is given beside it).
  A centre pulled towards the middle lowers the MTE of a row whose centres are on the wrong side;
- *azimuth error*: the mean angle about the vertical through ``m`` between a predicted centre and the true one
  (90° on average for a centre on a random side; 0° on the right one).

Two references: ``mean_pose`` (every query at the mean contemporary camera: no photo used) and *random azimuth*
(each true camera turned about the vertical through ``m`` to 360 evenly spaced azimuths: the MTE of a method
that finds the right distance and height and a random side); and for bench_localise.py's held-out contemporary
frames, the mean pose of the other posed frames. Writes benchmark/results/chance_<scene>[_<tag>].json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).parent / "results"


def horizontal_parts(centres: np.ndarray, truths: np.ndarray, middle: np.ndarray) -> dict:
    """Radius (m) and azimuth error (°) of ``centres`` (N, 3) against ``truths`` (N, 3) about ``middle`` (3,)."""
    a, b = (np.asarray(x, float)[:, :2] - middle[:2] for x in (centres, truths))
    cos = (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
    return {
        "radius_m": float(np.linalg.norm(a, axis=1).mean()),
        "true_radius_m": float(np.linalg.norm(b, axis=1).mean()),
        "azimuth_error_deg": float(np.degrees(np.arccos(np.clip(cos, -1, 1))).mean()),
    }


def random_azimuth_mte(truths: np.ndarray, middle: np.ndarray, n: int = 360) -> float:
    """Mean distance (m) between each true centre and itself turned about the vertical through ``middle`` by n
    evenly spaced angles."""
    v = np.asarray(truths, float)[:, :2] - middle[:2]
    angles = (np.arange(n) + 0.5) * 2 * np.pi / n
    # |R v - v| = 2 |v| |sin(theta / 2)|
    return float((2 * np.linalg.norm(v, axis=1)[:, None] * np.abs(np.sin(angles / 2))[None]).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="demo")
    ap.add_argument("--root")
    ap.add_argument("--rows", nargs="+", required=True, help="prediction names under <scene>/predictions/")
    ap.add_argument("--tag", help="suffix of the results file (e.g. the backbone)")
    args = ap.parse_args()
    from baselines.mean_pose import mean_pose
    from baselines.registry import run_baseline
    from histscene.data import Scene
    from histscene.evaluation import load_predictions
    from histscene.evaluation.metrics import rotation_errors_deg

    scene = Scene.open(args.scene, args.root, split="test-exact", reveal_test_poses=True)
    truth = {q.query_id: q.cam_from_world for q in scene.test}
    middle = np.mean([f.cam_from_world.centre for f in scene.contemporary if f.cam_from_world is not None], axis=0)
    pred_dir = scene.layout.dir / "predictions"
    if not (pred_dir / "mean_pose.json").exists():
        run_baseline("mean_pose", scene.layout)
    rows, chance_te = {}, None
    for name in ["mean_pose", *[r for r in args.rows if r != "mean_pose"]]:
        path = pred_dir / f"{name}.json"
        if not path.exists():
            raise SystemExit(f"{path}: no such predictions (run the row first)")
        p = load_predictions(path)
        ok = [i for i, q in enumerate(p.ids) if not p.failed[i] and q in truth]
        ids = [p.ids[i] for i in ok]
        r_pred, t_pred = p.rotations[ok], p.translations[ok]
        centres = -np.einsum("nji,nj->ni", r_pred, t_pred)
        true_c = np.array([truth[q].centre for q in ids])
        true_r = np.stack([truth[q].rotation for q in ids])
        te = dict(zip(ids, np.linalg.norm(centres - true_c, axis=1), strict=True))
        chance_te = chance_te or te  # mean_pose's, which comes first
        rows[name] = {
            "predictions": str(path),
            "localised": len(ok),
            "queries": len(truth),
            "mte_m": float(np.mean(list(te.values()))),
            # mean_pose's MTE over the queries this row localised: the chance level for its own queries
            "mean_pose_mte_same_queries_m": float(np.mean([chance_te[q] for q in ids])),
            "mae_deg": float(rotation_errors_deg(true_r, r_pred).mean()),
            **horizontal_parts(centres, true_c, middle),
        }
    all_true = np.array([t.centre for t in truth.values()])
    # the same reference for bench_localise.py's held-out contemporary frames (every 8th posed frame by id)
    posed = sorted((f for f in scene.contemporary if f.cam_from_world is not None), key=lambda f: f.image_id)
    held = posed[7::8]
    ref = mean_pose([f.cam_from_world for f in posed if f not in held])
    held_t = np.array([np.linalg.norm(ref.centre - f.cam_from_world.centre) for f in held])
    held_rot = np.stack([f.cam_from_world.rotation for f in held])
    held_r = rotation_errors_deg(held_rot, np.broadcast_to(ref.rotation, held_rot.shape))
    out = {
        "what": "localiser rows against chance on the exact truth: MTE (m), MAE (deg), and the centre error's "
        "horizontal radius (m) and azimuth error (deg) about the contemporary cameras' mean centre",
        "scene": args.scene,
        "frame": "scene ENU metres; rotations cam_from_world",
        "middle_enu_m": middle.tolist(),
        "random_azimuth_mte_m": random_azimuth_mte(all_true, middle),
        "heldout_contemporary_mean_pose": {
            "what": "bench_localise.py's held-out contemporary frames (every 8th posed frame by id) scored against "
            "the mean pose of the other posed frames: the chance level of its heldout_contemporary_vs_sfm_pose",
            "frames": len(held),
            "mte_m": float(held_t.mean()),
            "median_te_m": float(np.median(held_t)),
            "mae_deg": float(held_r.mean()),
            "median_ae_deg": float(np.median(held_r)),
        },
        "rows": rows,
    }
    RESULTS.mkdir(exist_ok=True)
    dest = RESULTS / f"chance_{args.scene}{'_' + args.tag if args.tag else ''}.json"
    dest.write_text(json.dumps(out, indent=2) + "\n")
    h = out["heldout_contemporary_mean_pose"]
    print(f"random azimuth: MTE {out['random_azimuth_mte_m']:.1f} m; held-out contemporary frames against the mean "
          f"pose: MTE {h['mte_m']:.1f} m (median {h['median_te_m']:.1f}), MAE {h['mae_deg']:.1f}° (median "
          f"{h['median_ae_deg']:.1f})")  # fmt: skip
    for name, r in rows.items():
        print(f"{name:45s} MTE {r['mte_m']:5.1f} m (mean_pose {r['mean_pose_mte_same_queries_m']:.1f})  "
              f"MAE {r['mae_deg']:5.1f}°  radius {r['radius_m']:5.1f} m "
              f"(truth {r['true_radius_m']:.1f})  azimuth error {r['azimuth_error_deg']:5.1f}°")  # fmt: skip
    print(f"written to {dest}")


if __name__ == "__main__":
    main()
