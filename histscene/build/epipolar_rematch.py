"""Guided re-matching of posed contemporary pairs along the epipolar lines of their known relative pose
(``build.reconstruct.known_poses.guided_matching``), replacing the chance fundamental-matrix fits of the
verification."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from histscene.config import ReconstructConfig


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def epipolar_matches(
    x1: np.ndarray, d1: np.ndarray, x2: np.ndarray, d2: np.ndarray, f: np.ndarray, cfg: ReconstructConfig
) -> np.ndarray:
    """Guided matching of two images under a fundamental matrix ``f`` (x2ᵀ F x1 = 0).

    ``x1`` (n, 2) / ``x2`` (m, 2): keypoints (px); ``d1`` (n, 128) / ``d2`` (m, 128): unit descriptors
    (float32). A pair (i, j) is a candidate when each point lies within ``known_pose_guided_band_px`` of the
    other's epipolar line; each feature keeps its most similar candidate when it beats the second-best
    candidate by the ratio ``known_pose_guided_ratio`` (descriptor distances) and lies within
    ``known_pose_guided_max_distance``; only mutual choices stay. Returns (k, 2) feature indices (uint32).
    """
    h1 = np.c_[x1, np.ones(len(x1), np.float32)].astype(np.float32)
    h2 = np.c_[x2, np.ones(len(x2), np.float32)].astype(np.float32)
    f = f.astype(np.float32)
    lines2 = h1 @ f.T  # (n, 3) epipolar lines in image 2
    lines1 = h2 @ f  # (m, 3) epipolar lines in image 1
    alg = np.abs(h2 @ lines2.T)  # (m, n): |x2ᵀ F x1|
    band = cfg.known_poses.guided_band_px
    near = (alg <= band * np.hypot(lines2[:, 0], lines2[:, 1])[None, :]) & (
        alg <= band * np.hypot(lines1[:, 0], lines1[:, 1])[:, None]
    )
    j, i = np.nonzero(near)  # candidate pairs, sparse: a few % of all
    if len(i) == 0:
        return np.zeros((0, 2), np.uint32)
    dist = np.sqrt(np.maximum(2.0 - 2.0 * np.einsum("kd,kd->k", d1[i], d2[j]), 0.0))

    def best(rows: np.ndarray, cols: np.ndarray) -> dict[int, int]:
        """row -> its most similar candidate column, where the ratio test and the distance cap pass."""
        order = np.lexsort((dist, rows))
        r, c, d = rows[order], cols[order], dist[order]
        first = np.r_[True, r[1:] != r[:-1]]  # first (smallest distance) entry of each row
        idx = np.flatnonzero(first)
        nxt = idx + 1
        has_second = (nxt < len(r)) & (r[np.minimum(nxt, len(r) - 1)] == r[idx])
        second = np.where(has_second, d[np.minimum(nxt, len(r) - 1)], np.inf)
        ok = (d[idx] <= cfg.known_poses.guided_max_distance) & (d[idx] < cfg.known_poses.guided_ratio * second)
        return dict(zip(r[idx][ok].tolist(), c[idx][ok].tolist(), strict=True))

    j_of_i = best(i, j)
    i_of_j = best(j, i)
    out = [(a, b) for a, b in j_of_i.items() if i_of_j.get(b) == a]
    return np.array(out, np.uint32).reshape(-1, 2)


def guided_rematch(database: Path, recon: pycolmap.Reconstruction, cfg: ReconstructConfig) -> dict:
    """Re-match every matched pair of posed images in different rig frames under their known relative pose.

    The pose-derived fundamental matrix (current ``cam_from_world`` of both images, the model's cameras)
    replaces the chance fundamental-matrix fits of the verification: the pair's two-view geometry in
    ``database`` becomes the guided matches (``epipolar_matches``; configuration CALIBRATED, E, F and
    ``cam2_from_cam1`` from the poses). Pairs inside one rig frame (pure rotations) and pairs with an
    unposed image keep theirs; a pair with fewer than ``known_pose_min_matches`` guided matches keeps its
    old verification. Returns diagnostics (pairs, matches before/after).
    """
    db = pycolmap.Database.open(database)
    try:
        pair_ids, _ = db.read_all_matches()
        old = dict(zip(*db.read_two_view_geometries(), strict=True))
        feats: dict[int, tuple[np.ndarray, np.ndarray]] = {}

        def features(image_id: int) -> tuple[np.ndarray, np.ndarray]:
            if image_id not in feats:
                desc = db.read_descriptors(image_id).data.astype(np.float32)
                desc /= np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-9)
                feats[image_id] = (db.read_keypoints(image_id)[:, :2].astype(np.float32), desc)
            return feats[image_id]

        todo = []
        for pid in pair_ids:
            i1, i2 = (int(v) for v in pycolmap.pair_id_to_image_pair(pid))
            if i1 not in recon.images or i2 not in recon.images:
                continue
            a, b = recon.images[i1], recon.images[i2]
            if not (a.has_pose and b.has_pose) or a.frame_id == b.frame_id:
                continue
            rel = b.cam_from_world() * a.cam_from_world().inverse()
            if np.linalg.norm(rel.translation) >= 0.5:  # else duplicates / one position: no epipolar geometry
                todo.append((pid, i1, i2, rel))
        rewritten: list[tuple[int, int, pycolmap.TwoViewGeometry]] = []
        before = after = 0
        for pid, i1, i2, rel in tqdm(todo, desc="guided matching (known poses)", leave=False):
            t = np.asarray(rel.translation, float)
            e = _skew(t / np.linalg.norm(t)) @ rel.rotation.matrix()
            k1 = recon.cameras[recon.images[i1].camera_id].calibration_matrix()
            k2 = recon.cameras[recon.images[i2].camera_id].calibration_matrix()
            f = np.linalg.inv(k2).T @ e @ np.linalg.inv(k1)
            matches = epipolar_matches(*features(i1), *features(i2), f / np.linalg.norm(f), cfg)
            n_old = len(old[pid].inlier_matches) if pid in old else 0
            before += n_old
            if len(matches) < cfg.known_poses.min_matches:
                after += n_old
                continue
            geom = pycolmap.TwoViewGeometry()
            geom.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            geom.E, geom.F = e, f
            geom.cam2_from_cam1 = rel
            geom.inlier_matches = matches
            rewritten.append((i1, i2, geom))
            after += len(matches)
        with pycolmap.DatabaseTransaction(db):
            for i1, i2, geom in rewritten:
                if db.exists_two_view_geometry(i1, i2):
                    db.update_two_view_geometry(i1, i2, geom)
                else:
                    db.write_two_view_geometry(i1, i2, geom)
    finally:
        db.close()
    n_pairs, n_rewritten = len(todo), len(rewritten)
    return {"pairs_posed": n_pairs, "pairs_rewritten": n_rewritten, "matches_before": before, "matches_after": after}
