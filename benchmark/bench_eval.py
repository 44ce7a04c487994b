"""Evaluator throughput: vectorised scoring vs a plain Python loop, and ``histscene eval`` end to end.

1. Scores N synthetic queries (errors, recalls at every threshold, means and medians; no bootstrap) both
   ways in one run, checks they agree. Goal: >= 100 000 queries/s vectorised.
2. Runs ``histscene eval`` (a fresh Python process: imports, parse, validate, score, 2000-sample bootstrap,
   write summary.json + per_query.csv) on a 100 000-query predictions file and its ground truth, and records
   its wall time, CPU time and peak RSS. Goal: <= 10 s and <= 2 GiB. The 1-minute load average before and
   after is recorded: on a shared machine the wall time includes waiting for a core.

Writes benchmark/results/eval_throughput.json.

    nice -n 10 python benchmark/bench_eval.py [--queries 200000] [--loop-queries 20000] [--e2e-queries 100000]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from histscene.evaluation import metrics as M
from histscene.evaluation import write_predictions
from histscene.evaluation.thresholds import DEFAULT_THRESHOLDS as TH
from histscene.geometry import Pose, quat_wxyz_to_matrix
from histscene.layout import write_json

RESULTS = Path(__file__).parent / "results" / "eval_throughput.json"


def synthetic(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    r_gt = quat_wxyz_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))
    q2 = q + rng.normal(0, 0.3, (n, 4))
    r_pr = quat_wxyz_to_matrix(q2 / np.linalg.norm(q2, axis=1, keepdims=True))
    t_gt, t_pr = rng.normal(0, 10, (n, 3)), rng.normal(0, 10, (n, 3))
    fail = rng.random(n) < 0.1
    return r_gt, t_gt, r_pr, t_pr, fail


def score_vectorised(r_gt, t_gt, r_pr, t_pr, fail):
    te = M.translation_errors(M.camera_centres(r_gt, t_gt), M.camera_centres(r_pr, t_pr))
    re = M.rotation_errors_deg(r_gt, r_pr)
    te[fail] = np.nan
    re[fail] = np.nan
    return {
        "mte": float(M.nanmean(te)),
        "mae": float(M.nanmean(re)),
        "med_te": M.nanmedian(te),
        "med_ae": M.nanmedian(re),
        "rec_r": M.recall_at(re, TH.rotation_deg).tolist(),
        "rec_t": M.recall_at(te, TH.translation_m).tolist(),
        "rec_j": M.joint_recall_at(te, re, TH.joint_m_deg).tolist(),
    }


def score_loop(r_gt, t_gt, r_pr, t_pr, fail):
    r_gt, t_gt, r_pr, t_pr = r_gt.tolist(), t_gt.tolist(), r_pr.tolist(), t_pr.tolist()
    tes, res = [], []
    for i in range(len(r_gt)):
        if fail[i]:
            tes.append(None)
            res.append(None)
            continue
        a, b = r_gt[i], r_pr[i]
        ca = [-sum(a[j][k] * t_gt[i][j] for j in range(3)) for k in range(3)]
        cb = [-sum(b[j][k] * t_pr[i][j] for j in range(3)) for k in range(3)]
        tes.append(math.dist(ca, cb))
        tr = sum(a[j][k] * b[j][k] for j in range(3) for k in range(3))
        res.append(math.degrees(math.acos(min(1.0, max(-1.0, (tr - 1) / 2)))))
    n = len(tes)
    ok_t = [e for e in tes if e is not None]
    ok_r = [e for e in res if e is not None]
    return {
        "mte": sum(ok_t) / len(ok_t),
        "mae": sum(ok_r) / len(ok_r),
        "med_te": float(np.median(ok_t)),
        "med_ae": float(np.median(ok_r)),
        "rec_r": [sum(1 for e in ok_r if e <= t) / n for t in TH.rotation_deg],
        "rec_t": [sum(1 for e in ok_t if e <= t) / n for t in TH.translation_m],
        "rec_j": [
            sum(1 for a, b in zip(tes, res, strict=True) if a is not None and a <= tt and b <= rt) / n
            for tt, rt in TH.joint_m_deg
        ],
    }


def timed(fn, *args, repeats: int = 3):
    best, out = math.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn(*args)
        best = min(best, time.perf_counter() - t0)
    return best, out


def end_to_end(n: int) -> dict:
    """``histscene eval`` of n synthetic queries (10 % failed) in a child process: wall, CPU, peak RSS."""
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        r_gt, t_gt, r_pr, t_pr, fail = synthetic(n, seed=1)
        ids = [f"bench/bench-q{i:07d}" for i in range(n)]
        gt = {
            "format": "histscene-gt/1",
            "scene": "bench",
            "dataset_version": "bench",
            "split": "test",
            "frame": "ENU",
            "metric": True,
            "units": "m",
            "queries": {
                q: {"qvec_wxyz": Pose(r_gt[i], t_gt[i]).qvec_wxyz.tolist(), "tvec": t_gt[i].tolist()}
                for i, q in enumerate(ids)
            },
        }
        write_json(d / "bench" / "gt" / "test.json", gt)
        write_predictions(
            d / "p.json", "bench", {q: None if fail[i] else Pose(r_pr[i], t_pr[i]) for i, q in enumerate(ids)}
        )
        cmd = [
            sys.executable,
            "-m",
            "histscene.cli",
            "eval",
            str(d / "p.json"),
            "--root",
            str(d),
            "--out",
            str(d / "out"),
        ]
        env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
        load_before = os.getloadavg()[0]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if proc.returncode != 0:
            raise RuntimeError(f"histscene eval failed: {proc.stderr[-2000:]}")
        summary = json.loads((d / "out" / "summary.json").read_text())
        sizes = {"predictions_MiB": (d / "p.json").stat().st_size / 2**20,
                 "ground_truth_MiB": (d / "bench" / "gt" / "test.json").stat().st_size / 2**20}  # fmt: skip
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    peak_gib = after.ru_maxrss * 1024 / 2**30  # Linux: KiB; the largest child so far (only this one ran)
    return {
        "queries": n,
        "command": "histscene eval p.json --root ROOT --out OUT (a fresh process)",
        "seconds": wall,
        "cpu_seconds": cpu,
        "peak_rss_GiB": peak_gib,
        "queries_per_s": n / wall,
        "load_average_1min": {"before": load_before, "after": os.getloadavg()[0], "cores": os.cpu_count()},
        "files": sizes,
        "scored_queries": summary["counts"]["queries"],
        "goal": {"seconds": 10.0, "peak_rss_GiB": 2.0},
        "goal_met": bool(wall <= 10.0 and peak_gib <= 2.0),
        "includes": "interpreter start + imports + read + validate + score + 2000-sample bootstrap + write CSV/JSON",
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--queries", type=int, default=200_000, help="queries scored by the vectorised path")
    ap.add_argument("--loop-queries", type=int, default=20_000, help="the loop scores this prefix (it is slow)")
    ap.add_argument("--e2e-queries", type=int, default=100_000, help="queries for the end-to-end histscene eval")
    args = ap.parse_args()
    data = synthetic(args.queries)
    t_vec, v = timed(score_vectorised, *data)
    sub = tuple(x[: args.loop_queries] for x in data)
    t_loop, lp = timed(score_loop, *sub, repeats=1)
    _, v_sub = timed(score_vectorised, *sub, repeats=1)
    agree = all(np.allclose(v_sub[k], lp[k], rtol=1e-9, atol=1e-9) for k in lp)
    vec_qps, loop_qps = args.queries / t_vec, args.loop_queries / t_loop
    result = {
        "benchmark": "histscene evaluator scoring throughput",
        "machine": {"python": platform.python_version(), "numpy": np.__version__, "processor": platform.machine()},
        "vectorised": {"queries": args.queries, "seconds": t_vec, "queries_per_s": vec_qps},
        "python_loop": {"queries": args.loop_queries, "seconds": t_loop, "queries_per_s": loop_qps},
        "speedup_ratio": vec_qps / loop_qps,
        "results_agree": bool(agree),
        "goal_queries_per_s": 100_000,
        "goal_met": bool(vec_qps >= 100_000),
        "scored": "translation + rotation errors, 6 + 7 + 3 recalls, means, medians; 10 % failures",
        "end_to_end": end_to_end(args.e2e_queries),
        "note": "measured on a machine shared with other work (2 cores): see load_average_1min",
    }
    write_json(RESULTS, result)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
