"""Library primitives against the hand-written code they replaced: agreement, accuracy and time.

    python benchmark/bench_primitives.py

Each hand-written function below is the former implementation, kept here only as the baseline of this
measurement. Writes ``benchmark/results/primitives.json``: quaternion <-> matrix (scipy ``Rotation``),
``rotation_between`` (``Rotation.align_vectors``), the known-pose rotation fit (``geometry.umeyama`` with
``centred=False``), the learned retrieval score (``kornia.feature.match_mnn``). Seeded: the same numbers each run
(times aside).

Two comparisons where the hand-written code is still the build's (nothing here switches the build):
``geometry.ransac_sim3`` vs ``pycolmap.estimate_sim3d_robust`` (LO-RANSAC) on synthetic correspondences with a
known similarity and known outliers, in 3-D and in the align stage's planar case (z = 0, GPS-like noise);
``learned.lift.triangulate`` vs ``pycolmap.estimate_triangulation`` (LO-RANSAC, reprojection error) on synthetic
points seen by 2-5 known cameras, some with one wrong observation. Accuracy against the truth and time per call.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from histscene.geometry import matrix_to_quat_wxyz, quat_wxyz_to_matrix, rotation_between, umeyama

RESULTS = Path(__file__).parent / "results"


def old_quat_to_matrix(q):
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
         np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
         np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2,
    )  # fmt: skip


def old_rotation_between(a, b):
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(np.dot(a, b))
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def old_kabsch(b, d):
    u, _, vt = np.linalg.svd(b.T @ d)
    return u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt


def old_mutual_neighbours(a, b, min_similarity=0.75):
    sim = a @ b.T
    ab, ba = sim.argmax(1), sim.argmax(0)
    return int(((ba[ab] == np.arange(len(a))) & (sim[np.arange(len(a)), ab] >= min_similarity)).sum())


def _sim3_case(rng, *, planar: bool, n: int = 300, outlier_frac: float = 0.3):
    """src (model units), dst (metres), the true dst_from_src (scale, R, t) and the true inlier mask."""
    src = rng.uniform(-50, 50, (n, 3))
    if planar:  # the align stage: levelled camera centres and GPS in the horizontal plane
        src[:, 2] = 0.0
        yaw = rng.uniform(-np.pi, np.pi)
        r = Rotation.from_euler("z", yaw).as_matrix()
        noise = np.c_[rng.normal(0, 3.0, (n, 2)), np.zeros(n)]  # street-level GPS, m per axis
    else:
        r = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        noise = rng.normal(0, 0.1, (n, 3))
    scale, t = rng.uniform(0.5, 3.0), rng.uniform(-100, 100, 3) * ([1, 1, 0] if planar else 1)
    dst = scale * src @ r.T + t + noise
    bad = rng.random(n) < outlier_frac
    shift = rng.normal(size=(bad.sum(), 3)) * ([1, 1, 0] if planar else 1)
    shift *= rng.uniform(30, 150, (bad.sum(), 1)) / np.linalg.norm(shift, axis=1, keepdims=True)
    dst[bad] += shift
    return src, dst, (scale, r, t), ~bad


def compare_sim3(rng, *, planar: bool, trials: int = 40) -> dict:
    """ransac_sim3 vs pycolmap.estimate_sim3d_robust: errors of the fitted similarity against the truth."""
    import pycolmap

    from histscene.geometry import ransac_sim3

    threshold = 8.0 if planar else 0.5  # align's ransac_threshold_m; 5 sigma of the 3-D noise
    rows = {"hand_written": [], "pycolmap": []}
    for k in range(trials):
        src, dst, (s0, r0, t0), truth = _sim3_case(rng, planar=planar)
        t_a = time.perf_counter()
        model, mask = ransac_sim3(src, dst, inlier_threshold=threshold, seed=k)
        t_b = time.perf_counter()
        opts = pycolmap.RANSACOptions(max_error=threshold, random_seed=k)
        got = pycolmap.estimate_sim3d_robust(src, dst, opts)
        t_c = time.perf_counter()
        fits = [("hand_written", model.scale, model.rotation, model.translation, mask, t_b - t_a)]
        if got is not None:
            g = got["tgt_from_src"]
            fits.append(("pycolmap", g.scale, g.rotation.matrix(), np.asarray(g.translation), got["inlier_mask"],
                         t_c - t_b))  # fmt: skip
        else:
            rows["pycolmap"].append(None)
        clean = s0 * src[truth] @ r0.T + t0  # where the true inliers belong, noise-free
        for name, s, r, t, m, dt in fits:
            m = np.asarray(m, bool)
            rows[name].append({
                "rotation_err_deg": float(np.degrees(Rotation.from_matrix(r @ r0.T).magnitude())),
                "scale_rel_err": float(abs(s / s0 - 1)),
                "mean_point_err_m": float(np.linalg.norm(s * src[truth] @ r.T + t - clean, axis=1).mean()),
                "inlier_recall": float((m & truth).sum() / truth.sum()),
                "inlier_precision": float((m & truth).sum() / max(m.sum(), 1)),
                "ms": dt * 1e3,
            })  # fmt: skip
    out = {"trials": trials, "correspondences": 300, "outlier_share": 0.3, "threshold_m": threshold}
    for name, rs in rows.items():
        ok = [r for r in rs if r is not None]
        out[name] = {"failed": len(rs) - len(ok)} | {  # failed: no model returned
            f"{stat}_{key}": float(fn([r[key] for r in ok]))
            for key in (ok[0] if ok else ())
            for stat, fn in (("median", np.median), ("max", np.max))
        }
    return out


def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(3, 4) cam_from_world of a level camera at ``centre`` looking at ``target`` (x right, y down, z forward)."""
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    r = np.stack([x, np.cross(z, x), z])
    return np.c_[r, -r @ centre]


def compare_triangulation(rng, *, points: int = 2000, min_angle_deg: float = 1.5, max_error_px: float = 4.0) -> dict:
    """learned.lift.triangulate vs pycolmap.estimate_triangulation on points seen by 2-5 known cameras."""
    import pycolmap

    from histscene.build.learned.lift import triangulate

    f, w, h = 800.0, 1024, 768
    cam = pycolmap.Camera(model="SIMPLE_PINHOLE", width=w, height=h, params=[f, w / 2, h / 2])
    opts = pycolmap.EstimateTriangulationOptions(
        min_tri_angle=np.radians(min_angle_deg), residual_type=pycolmap.TriangulationResidualType.REPROJECTION_ERROR
    )
    opts.ransac.max_error = max_error_px
    stats = {"hand_written": {"err": [], "s": 0.0}, "pycolmap": {"err": [], "s": 0.0}}
    n_with_outlier = 0
    for _ in range(points):
        x = rng.uniform(-10, 10, 3)
        k = int(rng.integers(2, 6))
        centres = x + np.c_[rng.uniform(-25, 25, (k, 2)), rng.uniform(-3, 3, k)]
        centres[:, :2] += 10 * np.sign(centres[:, :2] - x[:2])  # 10-35 m from the point
        ps = [_look_at(c, x + rng.normal(0, 2, 3)) for c in centres]
        pix = []
        for p in ps:
            c = p[:, :3] @ x + p[:, 3]
            pix.append(f * c[:2] / c[2] + [w / 2, h / 2] + rng.normal(0, 0.5, 2))
        pix = np.array(pix)
        if k >= 3 and rng.random() < 0.3:  # one wrong match
            pix[int(rng.integers(k))] += rng.normal(size=2) * 40
            n_with_outlier += 1
        norm = (pix - [w / 2, h / 2]) / f
        t0 = time.perf_counter()
        a = triangulate(list(zip(ps, norm, strict=True)), min_angle_deg=min_angle_deg, max_error_px=max_error_px,
                        focal_px=[f] * k)  # fmt: skip
        t1 = time.perf_counter()
        rigs = [pycolmap.Rigid3d(pycolmap.Rotation3d(p[:, :3]), p[:, 3]) for p in ps]
        t2 = time.perf_counter()
        b = pycolmap.estimate_triangulation(pix, rigs, [cam] * k, opts)
        t3 = time.perf_counter()
        for name, got, dt in (("hand_written", a, t1 - t0), ("pycolmap", None if b is None else b["xyz"], t3 - t2)):
            stats[name]["s"] += dt
            stats[name]["err"].append(np.nan if got is None else float(np.linalg.norm(np.asarray(got) - x)))
    out = {"points": points, "with_one_wrong_observation": n_with_outlier, "noise_px": 0.5,
           "min_angle_deg": min_angle_deg, "max_error_px": max_error_px}  # fmt: skip
    both = np.isfinite(stats["hand_written"]["err"]) & np.isfinite(stats["pycolmap"]["err"])
    for name, st in stats.items():
        e = np.array(st["err"])
        kept = e[np.isfinite(e)]
        out[name] = {
            "returned": int(len(kept)),
            "median_err_m": float(np.median(kept)),
            "p95_err_m": float(np.percentile(kept, 95)),
            "returned_wrong_over_0_5m": int((kept > 0.5).sum()),
            "median_err_m_on_points_both_return": float(np.median(e[both])),
            "us_per_point": st["s"] / points * 1e6,
        }
    return out


def timed(fn, n):
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def main() -> int:
    rng = np.random.default_rng(0)
    out: dict = {}
    q = rng.normal(size=(100_000, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    r = old_quat_to_matrix(q)
    out["quat_to_matrix"] = {"rotations": len(q), "max_abs_diff": float(np.abs(r - quat_wxyz_to_matrix(q)).max())}
    back = np.array([matrix_to_quat_wxyz(m) for m in r[:20_000]])
    ref = np.where(q[:20_000, :1] < 0, -q[:20_000], q[:20_000])
    out["matrix_to_quat"] = {"rotations": 20_000, "max_abs_diff_to_truth": float(np.abs(back - ref).max())}
    err_old, err_new = [], []
    for _ in range(20_000):
        a, b = rng.normal(size=3), rng.normal(size=3)
        bn = b / np.linalg.norm(b)
        err_old.append(np.linalg.norm(old_rotation_between(a, b) @ (a / np.linalg.norm(a)) - bn))
        err_new.append(np.linalg.norm(rotation_between(a, b) @ (a / np.linalg.norm(a)) - bn))
    out["rotation_between"] = {"pairs": 20_000, "max_err_hand_written": float(max(err_old)),
                               "max_err_align_vectors": float(max(err_new))}  # fmt: skip
    equal, worst = 0, 0.0
    for k in range(20_000):
        n = 2 if k % 2 == 0 else 50
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        b = d @ Rotation.random(random_state=k).as_matrix().T + rng.normal(0, 0.01, (n, 3))
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        r1, r2 = old_kabsch(b, d), umeyama(d, b, with_scale=False, centred=False).rotation
        equal += int(np.array_equal(r1, r2))
        worst = max(worst, float(np.abs(r1 - r2).max()))
    d = rng.normal(size=(2, 3))
    out["rotation_at_centre_fit"] = {
        "cases": 20_000, "bitwise_equal": equal, "max_abs_diff": worst,
        "us_per_2_vector_fit_hand_written": timed(lambda: old_kabsch(d, d), 5000),
        "us_per_2_vector_fit_umeyama": timed(lambda: umeyama(d, d, with_scale=False, centred=False), 5000),
    }  # fmt: skip
    import torch

    from histscene.build.learned import mutual_neighbours

    torch.set_num_threads(1)
    diff, t_old, t_new = 0, 0.0, 0.0
    for _ in range(30):
        a = rng.normal(size=(2048, 128)).astype(np.float32)
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        b = np.r_[a[rng.permutation(2048)[:1500]] + rng.normal(0, 0.05, (1500, 128)), rng.normal(size=(500, 128))]
        b = (b / np.linalg.norm(b, axis=1, keepdims=True)).astype(np.float32)
        t0 = time.perf_counter()
        n_old = old_mutual_neighbours(a, b)
        t1 = time.perf_counter()
        n_new = mutual_neighbours(a, b)
        t_old, t_new = t_old + t1 - t0, t_new + time.perf_counter() - t1
        diff += abs(n_old - n_new)
    out["mutual_neighbours"] = {"sets": 30, "size": [2048, 2000], "count_differences": diff,
                                "ms_numpy": t_old / 30 * 1e3, "ms_kornia_match_mnn": t_new / 30 * 1e3}  # fmt: skip
    out["sim3_3d"] = compare_sim3(np.random.default_rng(1), planar=False)
    out["sim3_planar_align"] = compare_sim3(np.random.default_rng(2), planar=True)
    out["triangulation"] = compare_triangulation(np.random.default_rng(3))
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "primitives.json").write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
