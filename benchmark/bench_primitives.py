"""Library primitives against the hand-written code they replaced: agreement, accuracy and time.

    python benchmark/bench_primitives.py

Each hand-written function below is the former implementation, kept here only as the baseline of this
measurement. Writes ``benchmark/results/primitives.json``: quaternion <-> matrix (scipy ``Rotation``),
``rotation_between`` (``Rotation.align_vectors``), the known-pose rotation fit (``geometry.umeyama`` with
``centred=False``), the learned retrieval score (``kornia.feature.match_mnn``). Seeded: the same numbers each run
(times aside).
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
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "primitives.json").write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
