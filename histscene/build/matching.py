"""Pairwise feature matching shared by the build stages: exact mutual nearest neighbours with a ratio test, and
the one fundamental-matrix verifier (MAGSAC, with plain RANSAC where OpenCV's USAC fails)."""

from __future__ import annotations

import logging

import cv2
import numpy as np

from histscene.config import RegisterConfig

log = logging.getLogger("histscene.matching")


def fundamental_inliers(
    pts1: np.ndarray, pts2: np.ndarray, max_error_px: float, *, confidence: float, max_iters: int = 10000
) -> np.ndarray | None:
    """Inlier mask (K,) bool of the fundamental matrix that fits most of pts1 (K, 2) <-> pts2 (K, 2), px; or None.

    OpenCV's MAGSAC (``USAC_MAGSAC``); where it raises on a near-degenerate set ("!model.empty()"), plain RANSAC
    with the same threshold; None when neither finds a model.
    """
    try:
        _, mask = cv2.findFundamentalMat(pts1, pts2, cv2.USAC_MAGSAC, max_error_px, confidence, max_iters)
    except cv2.error as exc:
        log.debug(f"MAGSAC failed on {len(pts1)} matches ({exc}); fundamental matrix by RANSAC instead")
        try:
            _, mask = cv2.findFundamentalMat(pts1, pts2, cv2.FM_RANSAC, max_error_px, confidence, max_iters)
        except cv2.error:
            mask = None
    return None if mask is None else mask.ravel().astype(bool)


def mutual_ratio_matches(desc1: np.ndarray, desc2: np.ndarray, ratio: float, block: int = 2048) -> np.ndarray:
    """Mutual nearest neighbours (L2) that pass Lowe's ratio test, exact, by blocked matrix products.

    desc1 (N, 128), desc2 (M, 128) uint8 or float. Returns (K, 2) index pairs into desc1 and desc2.
    """
    if len(desc1) == 0 or len(desc2) < 2:
        return np.zeros((0, 2), int)
    a = desc1.astype(np.float32)
    b = desc2.astype(np.float32)
    b2 = (b**2).sum(1)
    best = np.empty(len(a), np.int64)
    best_d = np.empty(len(a), np.float32)
    second_d = np.empty(len(a), np.float32)
    col_best_d = np.full(len(b), np.inf, np.float32)
    col_best = np.full(len(b), -1, np.int64)
    for start in range(0, len(a), block):
        blk = a[start : start + block]
        d = np.maximum((blk**2).sum(1)[:, None] + b2[None] - 2.0 * blk @ b.T, 0.0)
        two = np.argpartition(d, 1, axis=1)[:, :2]
        d2 = np.take_along_axis(d, two, axis=1)
        swap = d2[:, 1] < d2[:, 0]
        two[swap] = two[swap][:, ::-1]
        d2[swap] = d2[swap][:, ::-1]
        best[start : start + len(blk)] = two[:, 0]
        best_d[start : start + len(blk)] = d2[:, 0]
        second_d[start : start + len(blk)] = d2[:, 1]
        col = d.argmin(axis=0)
        col_d = d[col, np.arange(len(b))]
        better = col_d < col_best_d
        col_best_d[better] = col_d[better]
        col_best[better] = col[better] + start
    idx = np.arange(len(a))
    ok = (np.sqrt(best_d) <= ratio * np.sqrt(second_d)) & (col_best[best] == idx)
    return np.c_[idx[ok], best[ok]]


def verified_matches(
    kp1: np.ndarray, desc1: np.ndarray, kp2: np.ndarray, desc2: np.ndarray, cfg: RegisterConfig
) -> tuple[np.ndarray, np.ndarray, int]:
    """Mutual nearest neighbours with a relaxed ratio test, then fundamental-matrix RANSAC.

    kp1 (N, 2), desc1 (N, 128); kp2 (M, 2), desc2 (M, 128). Returns the verified feature indices into image 1
    (K,) and image 2 (K,) — empty unless at least ``cfg.min_pair_inliers`` and ``cfg.min_pair_inlier_ratio`` of
    the ratio-test matches survive — and the number of matches after the ratio test.
    """
    empty = np.zeros(0, int)
    m = mutual_ratio_matches(desc1, desc2, cfg.ratio_test)
    n_ratio = len(m)
    if n_ratio < max(cfg.min_pair_inliers, 8):
        return empty, empty, n_ratio
    ok = fundamental_inliers(
        kp1[m[:, 0]].astype(np.float32), kp2[m[:, 1]].astype(np.float32), cfg.verify_max_error_px, confidence=0.9999
    )
    if ok is None:
        return empty, empty, n_ratio
    # the epipolar constraint is one-dimensional: among ~100 random matches a best-of-RANSAC F finds 15-20
    # "inliers" by chance, so a pair needs both a count and a share of them
    if ok.sum() < cfg.min_pair_inliers or ok.mean() < cfg.min_pair_inlier_ratio:
        return empty, empty, n_ratio
    return m[ok, 0], m[ok, 1], n_ratio
