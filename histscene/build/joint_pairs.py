"""Joint registration's historic pairs: which photos to match, how a pair is verified, and which photos are the
same scan (:mod:`histscene.build.joint`)."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
from tqdm import tqdm

from histscene.build.matching import verified_matches
from histscene.config import RegisterConfig


def candidate_pairs(keeps: dict[str, dict], ids: list[str], per_photo: int, *, k: int = 8) -> set[tuple[str, str]]:
    """The photo pairs worth matching: each photo with the ``per_photo`` others its descriptors vote for most.

    One FLANN index over every photo's descriptors; each descriptor votes for the other photos among its ``k``
    nearest neighbours that are nearer than 0.8 × the ``k``-th (the background distance), once per photo.
    Votes are summed both ways. ``per_photo`` ≤ 0 or ≥ the number of other photos: every pair.
    """
    if per_photo <= 0 or per_photo >= len(ids) - 1:
        return {(a, b) for n, a in enumerate(ids) for b in ids[n + 1 :]}
    desc = np.concatenate([keeps[i]["desc"] for i in ids]).astype(np.float32)
    owner = np.concatenate([np.full(len(keeps[i]["desc"]), n) for n, i in enumerate(ids)])
    cv2.setRNGSeed(0)  # FLANN's randomised kd-trees: the same votes on every run
    index = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 32})
    index.add([desc])
    index.train()
    votes = np.zeros((len(ids), len(ids)))
    for n, photo in enumerate(ids):
        for neigh in index.knnMatch(keeps[photo]["desc"].astype(np.float32), k=k):
            if len(neigh) < k:
                continue
            bound = 0.8 * neigh[-1].distance
            hit = {int(owner[m.trainIdx]) for m in neigh[:-1] if m.distance < bound} - {n}
            for o in hit:
                votes[n, o] += 1
    votes = votes + votes.T
    pairs = set()
    for n, photo in enumerate(ids):
        for o in np.argsort(-votes[n], kind="stable")[:per_photo]:
            if o != n and votes[n, o] > 0:
                pairs.add(tuple(sorted((photo, ids[o]))))
    return pairs


def sift_pair_match(cfg: RegisterConfig):
    """The SIFT path's pairwise verification as a ``pair_match(keep_a, keep_b) -> (K, 2)`` for
    :func:`match_historic`: mutual nearest neighbours, ratio test, fundamental-matrix RANSAC, gated by
    ``joint.min_pair_inliers`` and ``joint.min_pair_inlier_ratio``."""
    jc = cfg.joint
    gate = dataclasses.replace(
        cfg, min_pair_inliers=jc.min_pair_inliers, min_pair_inlier_ratio=jc.min_pair_inlier_ratio
    )

    def pair_match(ka: dict, kb: dict) -> np.ndarray:
        qa, qb, _ = verified_matches(ka["kp"], ka["desc"], kb["kp"], kb["desc"], gate)
        return np.c_[qa, qb].astype(int)

    return pair_match


def match_historic(
    keeps: dict[str, dict], cfg: RegisterConfig, pair_match=None
) -> tuple[dict[tuple[str, str], np.ndarray], int]:
    """Verified matches (K, 2) feature indices between the candidate pairs of photos (pairwise, as retrieval),
    and the number of candidate pairs matched. ``pair_match(keep_a, keep_b)``: the verified matches of one pair,
    empty where the pair does not count (default: :func:`sift_pair_match`)."""
    jc = cfg.joint
    pair_match = pair_match or sift_pair_match(cfg)
    ids = sorted(i for i, k in keeps.items() if len(k.get("kp", ())) >= jc.min_pair_inliers)
    matches = {}
    candidates = sorted(candidate_pairs(keeps, ids, cfg.joint.pairs_per_photo)) if len(ids) >= 2 else []
    for a, b in tqdm(candidates, desc="match historic pairs", unit="pair", disable=None):
        m = pair_match(keeps[a], keeps[b])
        if len(m):
            matches[(a, b)] = m
    return matches, len(candidates)


SAME_SCAN_SHARE = 0.9  # matches that fit one 2-D similarity for two photos to count as the same scan, at least
SAME_SCAN_TOL = 0.002  # ... within this fraction of the image diagonal
SAME_SCAN_MATCHED = 0.6  # ... and matches of at least this share of the smaller photo's keypoints


def same_scans(
    matches: dict[tuple[str, str], np.ndarray], keeps: dict[str, dict], sizes: dict[str, tuple[int, int]]
) -> dict[str, str]:
    """Photos that are the same scan at another size (or a crop of it): photo id -> the photo it repeats.

    A pair is one scan when its verified matches are ≥ ``SAME_SCAN_MATCHED`` of the smaller photo's keypoints
    and ≥ ``SAME_SCAN_SHARE`` of them fit one 2-D similarity (scale, rotation, shift: OpenCV's RANSAC
    ``estimateAffinePartial2D``) within ``SAME_SCAN_TOL`` of the image diagonal. Both are needed: two frontal
    views of a flat façade from different distances fit a similarity nearly as well (montbenon-dev: 92 % of the
    matches within 0.5 % of the diagonal, 69 % within 0.2 %, 50 % of the keypoints matched), where a scan at
    half size gives 97 % within 0.2 % with 71 % of its keypoints matched. Of each group of one scan the image
    with most pixels (on a tie the first id) is kept.
    """
    cv2.setRNGSeed(0)  # the similarity's RANSAC: the same answer on every run
    group = {i: i for pair in matches for i in pair}  # union-find over the pairs that are one scan

    def root(i: str) -> str:
        while group[i] != i:
            i = group[i]
        return i

    for (a, b), m in sorted(matches.items()):
        if len(m) < 8 or len(m) < SAME_SCAN_MATCHED * min(len(keeps[a]["kp"]), len(keeps[b]["kp"])):
            continue
        ua = np.asarray(keeps[a]["kp"], np.float32)[m[:, 0]]
        ub = np.asarray(keeps[b]["kp"], np.float32)[m[:, 1]]
        tol = SAME_SCAN_TOL * float(np.hypot(*sizes[b]))
        _, inl = cv2.estimateAffinePartial2D(ua, ub, method=cv2.RANSAC, ransacReprojThreshold=tol, maxIters=2000,
                                             confidence=0.999, refineIters=10)  # fmt: skip
        if inl is not None and inl.mean() >= SAME_SCAN_SHARE:
            group[root(a)] = root(b)
    members: dict[str, list[str]] = {}
    for i in sorted(group):
        members.setdefault(root(i), []).append(i)
    out = {}
    for photos in members.values():
        # the kept scan: the most pixels, then the first id
        kept = min(photos, key=lambda i: (-sizes[i][0] * sizes[i][1], i))
        out.update({i: kept for i in photos if i != kept})
    return out
