"""Stage *register*: historic photographs into the contemporary model by SIFT and PnP-RANSAC.

For each historic image: contrast normalisation (CLAHE; grey, low-contrast scans lose most SIFT responses
without it) -> SIFT at a higher resolution and feature budget than the contemporary images -> matches to the
features of the contemporary images that observe model points (one FLANN index over all those observations;
a match's 3-D point comes through the model's tracks) with a ratio test against the nearest *other* 3-D point
-> ``pycolmap.estimate_and_refine_absolute_pose`` with the focal length unknown -> the acceptance rule.

A pose is accepted only if it passes every documented check (``RegisterConfig``): enough PnP inliers, inlier
ratio, inlier reprojection RMSE, a plausible focal length, the camera not below ground nor absurdly high, and
its view direction not pointing at the sky. A failure stays a failure: its pose columns are NaN.

Per-image results go to ``registration/work/<image id>.json`` as they finish, so an interrupted run resumes;
the table ``registration/historic.parquet`` is written at the end.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import multiprocessing
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from types import SimpleNamespace

import cv2
import numpy as np
import pandas as pd
import pycolmap
from tqdm import tqdm

from histscene.build.align import read_alignment
from histscene.build.images import read_grey, read_rgb
from histscene.build.ingest import read_manifest
from histscene.build.reconstruct import load_model
from histscene.build.refine import refine_pose_intrinsics
from histscene.config import RegisterConfig, SceneConfig
from histscene.geometry import Pose
from histscene.layout import SceneLayout, atomic_path, read_json, write_json, write_parquet

log = logging.getLogger("histscene.register")

POSE_CONVENTION = "cam_from_world, OpenCV axes, quaternion (w, x, y, z)"


# --------------------------------------------------------------------------- preprocessing + features


def preprocess(grey: np.ndarray, cfg: RegisterConfig) -> np.ndarray:
    """Contrast normalisation of a greyscale uint8 image (H, W) as configured."""
    if cfg.preprocess == "none" or cfg.naive:
        return grey
    if cfg.preprocess not in PREPROCESS:
        raise ValueError(f"build.register.preprocess {cfg.preprocess!r} must be one of {sorted(PREPROCESS)}")
    return PREPROCESS[cfg.preprocess](grey, cfg)


def _clahe(grey: np.ndarray, cfg: RegisterConfig) -> np.ndarray:
    tiles = max(2, int(round(max(grey.shape) / 128)))
    return cv2.createCLAHE(clipLimit=cfg.clahe_clip, tileGridSize=(tiles, tiles)).apply(grey)


def _gamma(grey: np.ndarray, cfg: RegisterConfig) -> np.ndarray:
    """Gamma that maps the image's median grey to mid-grey (faded prints are light, sepia ones dark)."""
    med = max(float(np.median(grey)), 1.0) / 255.0
    g = np.log(0.5) / np.log(med) if 0 < med < 1 else 1.0
    lut = np.clip(255.0 * (np.arange(256) / 255.0) ** g, 0, 255).astype(np.uint8)
    return cv2.LUT(grey, lut)


PREPROCESS = {
    "none": lambda grey, cfg: grey,
    "clahe": _clahe,
    "gamma": _gamma,
    "gamma+clahe": lambda grey, cfg: _clahe(_gamma(grey, cfg), cfg),
}


def extract_sift(
    grey: np.ndarray, *, max_image_size: int, max_num_features: int, border_frac: float = 0.0, **sift
) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints (N, 2) in full-resolution pixel coordinates and uint8 RootSIFT descriptors (N, 128).

    ``border_frac``: features within this fraction of the image size from any edge are dropped (mounts,
    borders and captions of archival prints); ``sift``: extra ``pycolmap.SiftExtractionOptions`` fields.
    """
    h, w = grey.shape
    scale = 1.0
    if max(h, w) > max_image_size:
        scale = max(h, w) / max_image_size
        grey = cv2.resize(grey, (round(w / scale), round(h / scale)), interpolation=cv2.INTER_AREA)
    opts = pycolmap.FeatureExtractionOptions()
    opts.sift.max_num_features = max_num_features
    for k, v in sift.items():
        setattr(opts.sift, k, v)
    opts.num_threads = 1
    extractor = pycolmap.FeatureExtractor.create(opts)
    kp, desc = extractor.extract_from_uint8_array(np.ascontiguousarray(grey))
    kp = pycolmap.keypoints_to_matrix(kp)[:, :2].astype(np.float64) * scale
    desc = np.asarray(desc.data, np.uint8)
    if border_frac > 0 and len(kp):
        bx, by = border_frac * w, border_frac * h
        keep = (kp[:, 0] >= bx) & (kp[:, 0] < w - bx) & (kp[:, 1] >= by) & (kp[:, 1] < h - by)
        kp, desc = kp[keep], desc[keep]
    return kp, desc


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
    _, mask = cv2.findFundamentalMat(
        kp1[m[:, 0]].astype(np.float32), kp2[m[:, 1]].astype(np.float32), cv2.USAC_MAGSAC,
        cfg.verify_max_error_px, 0.9999, 10000,
    )  # fmt: skip
    if mask is None:
        return empty, empty, n_ratio
    ok = mask.ravel().astype(bool)
    # the epipolar constraint is one-dimensional: among ~100 random matches a best-of-RANSAC F finds 15-20
    # "inliers" by chance, so a pair needs both a count and a share of them
    if ok.sum() < cfg.min_pair_inliers or ok.mean() < cfg.min_pair_inlier_ratio:
        return empty, empty, n_ratio
    return m[ok, 0], m[ok, 1], n_ratio


# --------------------------------------------------------------------------- the 3-D descriptor index


@dataclass
class PointIndex:
    """Descriptors of every model observation, each labelled with its 3-D point."""

    descriptors: np.ndarray  # (M, 128) float32
    point_ids: np.ndarray  # (M,) int64 point3D id of each descriptor
    image_ids: np.ndarray  # (M,) int64 contemporary image of each descriptor
    xyz: dict[int, np.ndarray]  # point3D id -> (3,) position in the model's (ENU) frame
    matcher: cv2.FlannBasedMatcher
    # per contemporary image: (keypoints (N, 2) px, uint8 descriptors (N, 128), point3D id per keypoint or -1)
    frames: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)
    lookups: dict = field(default_factory=dict)  # derived look-ups, built on first use

    @classmethod
    def build(cls, model: pycolmap.Reconstruction, database_path) -> PointIndex:
        db = pycolmap.Database.open(database_path)
        descs, pids, iids = [], [], []
        frames = {}
        try:
            for image_id, image in model.images.items():
                if not image.has_pose:
                    continue
                d = np.asarray(db.read_descriptors(image_id).data, np.uint8)
                idx = np.array(image.get_observation_point2D_idxs(), dtype=np.int64)
                if len(idx) == 0:
                    continue
                kp = np.asarray(db.read_keypoints(image_id), float)[:, :2]
                per_kp = np.full(len(kp), -1, dtype=np.int64)
                per_kp[idx] = [image.points2D[i].point3D_id for i in idx]
                frames[image_id] = (kp, d, per_kp)
                descs.append(d[idx])
                pids.append(np.array([image.points2D[i].point3D_id for i in idx], dtype=np.int64))
                iids.append(np.full(len(idx), image_id, dtype=np.int64))
        finally:
            db.close()
        if not descs:
            raise ValueError("the model has no observed 3-D points to register against")
        descriptors = np.concatenate(descs).astype(np.float32)
        cv2.setRNGSeed(0)  # FLANN's randomised kd-trees: the same index (and matches) on every run
        matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 96})
        matcher.add([descriptors])
        matcher.train()
        xyz = {pid: np.asarray(p.xyz, float) for pid, p in model.points3D.items()}
        return cls(descriptors, np.concatenate(pids), np.concatenate(iids), xyz, matcher, frames)

    def retrieve(self, desc: np.ndarray, *, top_k: int, ratio: float = 0.9, k: int = 8) -> list[int]:
        """The ``top_k`` contemporary images that receive most ratio-test votes from the query descriptors."""
        if len(desc) == 0:
            return []
        votes: dict[int, int] = {}
        for neigh in self.matcher.knnMatch(desc.astype(np.float32), k=k):
            if not neigh:
                continue
            pid = self.point_ids[neigh[0].trainIdx]
            second = next((m.distance for m in neigh[1:] if self.point_ids[m.trainIdx] != pid), None)
            if second is not None and neigh[0].distance > ratio * second:
                continue
            img = int(self.image_ids[neigh[0].trainIdx])
            votes[img] = votes.get(img, 0) + 1
        return [i for i, _ in sorted(votes.items(), key=lambda kv: (-kv[1], kv[0]))[:top_k]]

    def match_frames(
        self, kp: np.ndarray, desc: np.ndarray, image_ids: list[int], cfg: RegisterConfig
    ) -> tuple[np.ndarray, np.ndarray, dict]:
        """2-D -> 3-D matches through pairwise matching with each of ``image_ids``.

        Per frame: mutual nearest neighbours with a relaxed ratio test against the frame's features that lie
        on model tracks, then a fundamental-matrix RANSAC (strict geometric verification); each verified
        match gives a (query feature, point3D) pair. Returns (query indices (K,), point3D ids (K,),
        stats) with unique pairs.
        """
        pairs: set[tuple[int, int]] = set()
        stats = {"frames": len(image_ids), "frames_verified": 0, "raw": 0, "after_ratio": 0, "verified": 0}
        for image_id in image_ids:
            fkp, fdesc, fpid = self.frames[image_id]
            on_track = np.flatnonzero(fpid >= 0)  # only features on model tracks can give 2-D/3-D pairs
            qi, fi, n_ratio = verified_matches(kp, desc, fkp[on_track], fdesc[on_track], cfg)
            stats["after_ratio"] += n_ratio
            if len(qi) == 0:
                continue
            stats["frames_verified"] += 1
            stats["verified"] += len(qi)
            for a, b in zip(qi, fpid[on_track][fi], strict=True):
                pairs.add((int(a), int(b)))
        stats["raw"] = len(desc)
        if not pairs:
            return np.zeros(0, int), np.zeros(0, int), stats
        arr = np.array(sorted(pairs))
        return arr[:, 0], arr[:, 1], stats

    def _by_point(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(point ids (P,), positions (P, 3), first observation (P,), observation order (M,)), built once."""
        if "by_point" not in self.lookups:
            order = np.argsort(self.point_ids, kind="stable")
            pids, start = np.unique(self.point_ids[order], return_index=True)
            xyz = np.stack([self.xyz[int(p)] for p in pids]) if len(pids) else np.zeros((0, 3))
            self.lookups["by_point"] = (pids, xyz, start, order)
        return self.lookups["by_point"]

    def guided_match(
        self,
        kp: np.ndarray,
        desc: np.ndarray,
        pose: Pose,
        intrinsics: tuple[float, float, float],
        size: tuple[int, int],
        *,
        radius_px: float,
        ratio: float,
        max_distance: float,
    ) -> tuple[np.ndarray, np.ndarray, dict]:
        """2-D -> 3-D matches searched near the projections of every model point under a pose (guided matching).

        kp (N, 2) px, desc (N, 128); pose cam_from_world in the model's frame; intrinsics (f, cx, cy) px of a
        pinhole; size (width, height). Each model point in front of the camera is projected; the query features
        within ``radius_px`` of the projection are its candidates; a candidate's distance is the smallest to any
        observation of the point. A feature keeps its best point if that beats its best *other* candidate point
        by ``ratio`` and lies within ``max_distance`` (descriptor L2, uint8 RootSIFT units), and each point
        keeps its best feature.
        Returns (query indices (K,), point3D ids (K,), stats).
        """
        from scipy.spatial import cKDTree

        empty = np.zeros(0, int)
        pids, xyz, start, order = self._by_point()
        if len(kp) == 0 or len(pids) == 0:
            return empty, empty, {"projected": 0, "candidates": 0, "guided": 0}
        f, cx, cy = intrinsics
        w, h = size
        cam = pose.transform(xyz)
        z = cam[:, 2]
        front = z > 1e-6
        uv = f * cam[:, :2] / np.where(front, z, 1.0)[:, None] + [cx, cy]
        vis = np.flatnonzero(front & (uv[:, 0] > -radius_px) & (uv[:, 0] < w + radius_px) & (uv[:, 1] > -radius_px)
                             & (uv[:, 1] < h + radius_px))  # fmt: skip
        near = cKDTree(kp).query_ball_point(uv[vis], radius_px)
        cand_pt = np.repeat(vis, [len(n) for n in near])
        cand_kp = np.fromiter((i for n in near for i in n), dtype=np.int64, count=len(cand_pt))
        stats = {"projected": int(len(vis)), "candidates": int(len(cand_pt))}
        if len(cand_pt) == 0:
            return empty, empty, {**stats, "guided": 0}
        # every (candidate, observation of its point) pair; distance = min over the point's observations
        ends = np.r_[start[1:], len(order)]
        n_obs = ends[cand_pt] - start[cand_pt]
        pair = np.repeat(np.arange(len(cand_pt)), n_obs)
        offs = np.arange(len(pair)) - np.repeat(np.cumsum(n_obs) - n_obs, n_obs)
        obs = order[np.repeat(start[cand_pt], n_obs) + offs]
        a = desc[cand_kp[pair]].astype(np.float32)
        b = self.descriptors[obs]
        d_all = np.sqrt(np.maximum(((a - b) ** 2).sum(1), 0.0))
        dist = np.full(len(cand_pt), np.inf, np.float32)
        np.minimum.at(dist, pair, d_all)
        # per feature: best and second-best candidate point
        by_kp = np.lexsort((dist, cand_kp))
        kp_sorted, d_sorted, pt_sorted = cand_kp[by_kp], dist[by_kp], cand_pt[by_kp]
        first = np.r_[True, kp_sorted[1:] != kp_sorted[:-1]]
        idx_first = np.flatnonzero(first)
        has_second = np.r_[idx_first[1:], len(kp_sorted)] - idx_first > 1
        second = np.where(has_second, d_sorted[np.minimum(idx_first + 1, len(d_sorted) - 1)], np.inf)
        best_d = d_sorted[idx_first]
        ok = (best_d <= ratio * second) & (best_d <= max_distance)
        q, pt, bd = kp_sorted[idx_first][ok], pt_sorted[idx_first][ok], best_d[ok]
        if len(q) == 0:
            return empty, empty, {**stats, "guided": 0}
        # per point: its best feature
        o = np.lexsort((bd, pt))
        q, pt = q[o], pt[o]
        keep = np.r_[True, pt[1:] != pt[:-1]]
        q, pt = q[keep], pt[keep]
        stats["guided"] = int(len(q))
        return q, pids[pt], stats

    def match(self, desc: np.ndarray, *, ratio: float, k: int = 8) -> tuple[np.ndarray, np.ndarray, dict]:
        """2-D -> 3-D matches: (query feature indices (K,), point3D ids (K,), stats).

        Ratio test against the nearest neighbour that belongs to a *different* 3-D point (several
        observations of one point are not competitors); each 3-D point keeps its best 2-D match.
        """
        if len(desc) == 0:
            return np.zeros(0, int), np.zeros(0, int), {"raw": 0, "after_ratio": 0}
        knn = self.matcher.knnMatch(desc.astype(np.float32), k=k)
        q_idx, p_ids, dists = [], [], []
        for qi, neigh in enumerate(knn):
            if not neigh:
                continue
            best = neigh[0]
            pid = self.point_ids[best.trainIdx]
            second = next((m.distance for m in neigh[1:] if self.point_ids[m.trainIdx] != pid), None)
            if second is not None and best.distance > ratio * second:
                continue
            q_idx.append(qi)
            p_ids.append(pid)
            dists.append(best.distance)
        stats = {"raw": len(knn), "after_ratio": len(q_idx)}
        if not q_idx:
            return np.zeros(0, int), np.zeros(0, int), stats
        q_idx, p_ids, dists = np.array(q_idx), np.array(p_ids), np.array(dists)
        order = np.argsort(dists, kind="stable")
        _, first = np.unique(p_ids[order], return_index=True)
        keep = np.sort(order[first])
        return q_idx[keep], p_ids[keep], stats


# --------------------------------------------------------------------------- one image


def _reprojection(pose: Pose, f: float, cx: float, cy: float, pts3d: np.ndarray, pts2d: np.ndarray) -> np.ndarray:
    """Pinhole reprojection error (px) of each correspondence; points behind the camera get +inf."""
    cam = pose.transform(pts3d)
    z = cam[:, 2]
    uv = f * cam[:, :2] / np.where(z > 1e-9, z, 1.0)[:, None] + [cx, cy]
    err = np.linalg.norm(uv - pts2d, axis=1)
    return np.where(z > 1e-9, err, np.inf)


def feature_scale(width: int, height: int, detected_side: int) -> float:
    """Photo pixels per pixel of the downscaled copy its features were detected in (long side ``detected_side``)."""
    return max(1.0, max(width, height) / detected_side)


def acceptance(result: dict, cfg: RegisterConfig, *, metric: bool, ground_z: float) -> list[str]:
    """The reasons a PnP result is refused (empty: accepted).

    The RMSE bound is in the pixels the features were detected in (``result["feature_scale"]`` photo pixels
    each), so that a scan stored at a higher resolution than the detector uses is judged like the same scan
    stored at that resolution.
    """
    reasons = []
    if result["num_inliers"] < cfg.min_inliers:
        reasons.append(f"{result['num_inliers']} inliers < {cfg.min_inliers}")
    if result["inlier_ratio"] < cfg.min_inlier_ratio:
        reasons.append(f"inlier ratio {result['inlier_ratio']:.2f} < {cfg.min_inlier_ratio}")
    scale = result.get("feature_scale", 1.0)
    if result["reproj_rmse_px"] / scale > cfg.max_rmse_px:
        at = f" ({result['reproj_rmse_px'] / scale:.2f} px at the features' scale, 1/{scale:.2f})" if scale > 1 else ""
        reasons.append(f"reprojection RMSE {result['reproj_rmse_px']:.2f} px{at} > {cfg.max_rmse_px}")
    rel_f = result["focal_px"] / max(result["width"], result["height"])
    if not 0.3 <= rel_f <= 10:
        reasons.append(f"focal length {result['focal_px']:.0f} px is {rel_f:.2f}× the image size")
    pose = Pose.from_qt(result["qvec_wxyz"], result["tvec"])
    if result.get("depth_spread", np.inf) < cfg.min_depth_spread:
        reasons.append(
            f"weak perspective: the inliers' depths span {100 * result['depth_spread']:.1f} % of their distance "
            f"(< {100 * cfg.min_depth_spread:.0f} %), so focal length and distance cannot be told apart"
        )
    if result.get("rotation_std_deg", 0) > cfg.max_rotation_std_deg:
        reasons.append(f"rotation uncertain (σ {result['rotation_std_deg']:.2f}° > {cfg.max_rotation_std_deg}°)")
    if metric and result.get("centre_std_m", 0) > cfg.max_centre_std_m:
        d = result.get("distance_m", np.nan)
        of = f", {100 * result['centre_std_m'] / d:.1f} % of its {d:.0f} m distance" if d > 0 else ""
        reasons.append(f"camera centre uncertain (σ {result['centre_std_m']:.2f} m{of} > {cfg.max_centre_std_m} m)")
    if metric:
        height = pose.centre[2] - ground_z
        if not cfg.min_height_m <= height <= cfg.max_height_m:
            reasons.append(f"camera {height:.1f} m above the ground (allowed {cfg.min_height_m}…{cfg.max_height_m})")
        elevation = np.degrees(np.arcsin(np.clip(pose.optical_axis[2], -1, 1)))
        if elevation > 60:
            reasons.append(f"looks {elevation:.0f}° above the horizon")
    return reasons


def sift_max_side(cfg: RegisterConfig) -> int:
    """Long side (px) of the copy a historic photo's SIFT features are detected in."""
    return 1024 if cfg.naive else cfg.max_image_size


def historic_features(grey: np.ndarray, cfg: RegisterConfig) -> tuple[np.ndarray, np.ndarray]:
    """A historic photo's SIFT features as the register stage extracts them: (kp (N, 2) px, desc (N, 128))."""
    sift_keys = ("upright", "domain_size_pooling", "estimate_affine_shape")
    return extract_sift(
        preprocess(grey, cfg),
        max_image_size=sift_max_side(cfg),
        max_num_features=4096 if cfg.naive else cfg.max_num_features,
        border_frac=0.0 if cfg.naive else cfg.border_frac,
        **({} if cfg.naive else {k: getattr(cfg, k) for k in sift_keys}),
    )


def _features_job(job: tuple[str, RegisterConfig]) -> tuple[np.ndarray, np.ndarray, int, int, float]:
    """Worker: read one photo and extract its features (kp, desc, width, height, seconds)."""
    t0 = time.perf_counter()
    path, cfg = job
    grey = read_grey(path)
    kp, desc = historic_features(grey, cfg)
    return kp, desc, grey.shape[1], grey.shape[0], time.perf_counter() - t0


@contextlib.contextmanager
def _feature_stream(paths: list[str], cfg: RegisterConfig):
    """Features of ``paths`` in order, as an iterator of (kp, desc, width, height, seconds).

    With ``cfg.feature_workers`` > 1 they are extracted ahead in that many processes (pycolmap's SIFT holds
    the GIL, so threads would not overlap) while the caller matches the previous photos.
    """
    jobs = [(p, cfg) for p in paths]
    if cfg.feature_workers > 1 and len(jobs) > 1:
        ctx = multiprocessing.get_context("spawn")  # no fork of a process holding pycolmap/OpenMP threads
        pool = ProcessPoolExecutor(max_workers=min(cfg.feature_workers, len(jobs)), mp_context=ctx)
        try:
            yield pool.map(_features_job, jobs)
        finally:  # an interrupted stage does not wait for the photos nobody will register now
            pool.shutdown(wait=True, cancel_futures=True)
    else:
        yield map(_features_job, jobs)


def register_image(
    grey: np.ndarray,
    index: PointIndex,
    cfg: RegisterConfig,
    *,
    metric: bool,
    ground_z: float,
    keep: dict | None = None,
    features: tuple[np.ndarray, np.ndarray] | None = None,
    size: tuple[int, int] | None = None,
) -> dict:
    """Register one historic image; returns the per-image record (status, pose, intrinsics, counts).

    ``grey`` (H, W) uint8, or None when its ``features`` (kp, desc from :func:`historic_features`) and
    ``size`` (width, height) are given. ``keep``: filled with the photo's features (``kp`` (N, 2), ``desc``
    (N, 128)) and, when a pose was found, its PnP inlier correspondences (``inlier_q`` feature indices,
    ``inlier_pid`` point3D ids), for :func:`propagate`.
    """
    if features is None:
        h, w = grey.shape
        kp, desc = historic_features(grey, cfg)
    else:
        (w, h), (kp, desc) = size, features
    ratio = 0.8 if cfg.naive else cfg.ratio_test
    rec: dict = {"width": w, "height": h, "status": "failed"}
    rec["feature_scale"] = feature_scale(w, h, sift_max_side(cfg))
    rec["num_features"] = len(kp)
    if keep is not None:
        keep.update(kp=kp, desc=desc)
    if len(kp) == 0:
        rec["failure_reason"] = "no SIFT features (blank or featureless image)"
        return rec
    if cfg.matching == "retrieval" and not cfg.naive:
        frames = index.retrieve(desc, top_k=cfg.retrieval_top_k)
        q, pids, stats = index.match_frames(kp, desc, frames, cfg)
        rec["retrieved_frames"] = len(frames)
        rec["verified_frames"] = stats["frames_verified"]
    elif cfg.matching in ("global", "retrieval"):
        q, pids, stats = index.match(desc, ratio=ratio)
    else:
        raise ValueError(f"build.register.matching {cfg.matching!r} must be global or retrieval")
    rec["num_matches"] = stats["after_ratio"]
    return solve_pose(rec, kp, q, pids, index, cfg, metric=metric, ground_z=ground_z, keep=keep, desc=desc)


def _pnp(pts2d: np.ndarray, pts3d: np.ndarray, w: int, h: int, cfg: RegisterConfig):
    """PnP-RANSAC with unknown focal (pp at the centre): (pose, focal px, inlier mask (K,)) or None."""
    camera = pycolmap.Camera.create_from_model_name(0, "SIMPLE_PINHOLE", 1.2 * max(w, h), w, h)
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.estimate_focal_length = True
    est.ransac.max_error = 12.0 if cfg.naive else cfg.max_error_px
    est.ransac.random_seed = 0
    est.ransac.max_num_trials = 10000
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = True
    out = pycolmap.estimate_and_refine_absolute_pose(pts2d, pts3d, camera, est, ref)
    if out is None:
        return None
    pose = Pose(np.asarray(out["cam_from_world"].rotation.matrix()), np.asarray(out["cam_from_world"].translation))
    return pose, float(camera.focal_length), np.asarray(out["inlier_mask"], bool)


def _guided(
    kp: np.ndarray,
    desc: np.ndarray,
    q: np.ndarray,
    pids: np.ndarray,
    solution: tuple,
    index: PointIndex,
    cfg: RegisterConfig,
    w: int,
    h: int,
) -> tuple[np.ndarray, np.ndarray, tuple, list[dict]]:
    """Rounds of guided matching around a PnP solution; each round is kept only if it adds PnP inliers.

    The new correspondences are the guided matches plus the previous inliers (one feature per point and one
    point per feature). Returns the correspondences, the solution and the per-round stats.
    """
    rounds = []
    for _ in range(cfg.guided_rounds):
        pose, focal, mask = solution
        gq, gp, st = index.guided_match(
            kp, desc, pose, (focal, w / 2.0, h / 2.0), (w, h),
            radius_px=cfg.guided_radius_px, ratio=cfg.guided_ratio, max_distance=cfg.guided_max_distance,
        )  # fmt: skip
        cq, cp = np.r_[q[mask], gq], np.r_[pids[mask], gp]
        _, first = np.unique(cp, return_index=True)
        cq, cp = cq[np.sort(first)], cp[np.sort(first)]
        _, first = np.unique(cq, return_index=True)
        cq, cp = cq[np.sort(first)], cp[np.sort(first)]
        st["correspondences"] = int(len(cq))
        new = _pnp(kp[cq], np.array([index.xyz[p] for p in cp]), w, h, cfg) if len(cq) >= 6 else None
        st["inliers"] = int(new[2].sum()) if new is not None else 0
        rounds.append(st)
        if new is None or new[2].sum() <= mask.sum():
            break
        q, pids, solution = cq, cp, new
    return q, pids, solution, rounds


def solve_pose(
    rec: dict,
    kp: np.ndarray,
    q: np.ndarray,
    pids: np.ndarray,
    index: PointIndex,
    cfg: RegisterConfig,
    *,
    metric: bool,
    ground_z: float,
    keep: dict | None = None,
    desc: np.ndarray | None = None,
) -> dict:
    """PnP-RANSAC with unknown focal, guided matching, refinement of (pose, f, cx, cy), the acceptance rule.

    kp (N, 2) px and desc (N, 128) the photo's features (without ``desc`` no guided matching); q (K,) feature
    indices and pids (K,) point3D ids of the 2-D/3-D correspondences; ``rec`` (with ``width``, ``height``) is
    updated and returned. The inlier count and ratio the rule judges are those of the direct matches (before
    guided matching), so that guided matching cannot make a chance pose look supported.
    """
    w, h = rec["width"], rec["height"]
    q, pids = np.asarray(q, int), np.asarray(pids, int)
    rec["num_correspondences"] = len(q)
    if keep is not None:
        keep.update(q=q, pid=pids)
    if len(q) < 6:
        rec["failure_reason"] = f"only {len(q)} 2D-3D correspondences (need ≥ 6 for PnP)"
        return rec
    solution = _pnp(kp[q], np.array([index.xyz[p] for p in pids]), w, h, cfg)
    if solution is None:
        rec["failure_reason"] = f"PnP-RANSAC found no pose from {len(q)} correspondences"
        return rec
    direct_inliers, direct_ratio = int(solution[2].sum()), float(solution[2].mean())
    if desc is not None and not cfg.naive and cfg.guided_rounds and direct_inliers >= cfg.guided_min_inliers:
        q, pids, solution, rounds = _guided(kp, desc, q, pids, solution, index, cfg, w, h)
        rec["guided_rounds"] = rounds
    pose, focal, mask = solution
    pts2d = kp[q]
    pts3d = np.array([index.xyz[p] for p in pids])
    if keep is not None:
        keep.update(inlier_q=q[mask], inlier_pid=pids[mask])
    cx, cy = w / 2.0, h / 2.0
    centre_std = rot_std = focal_std = float("nan")
    if mask.sum() >= 12:
        # the refinement's covariance feeds the acceptance rule in every mode (the naive pipeline is judged by
        # the same rule); its pose and intrinsics are used only when principal-point refinement is on
        ref = refine_pose_intrinsics(pts2d[mask], pts3d[mask], pose, focal, w, h, pp_prior_frac=cfg.pp_prior_frac)
        depth = np.median(pose.transform(pts3d[mask])[:, 2])
        before = np.median(_reprojection(pose, focal, cx, cy, pts3d[mask], pts2d[mask]))
        # keep the refinement only when it converged to a nearby, better-fitting solution
        moved = np.linalg.norm(ref.pose.centre - pose.centre)
        converged = moved < 0.2 * depth and np.median(ref.residuals_px) <= before
        if cfg.refine_principal_point and not cfg.naive and converged:
            pose, focal, cx, cy = ref.pose, ref.focal_px, ref.cx, ref.cy
        centre_std, rot_std, focal_std = ref.centre_std_m, ref.rotation_std_deg, ref.focal_std_px
    err = _reprojection(pose, focal, cx, cy, pts3d[mask], pts2d[mask])
    depth = pose.transform(pts3d[mask])[:, 2]
    spread = float(np.subtract(*np.percentile(depth, [90, 10])) / np.median(depth)) if mask.sum() >= 6 else 0.0
    rec.update(
        {
            "qvec_wxyz": pose.qvec_wxyz.tolist(),
            "tvec": pose.translation.tolist(),
            "camera_model": "SIMPLE_PINHOLE",
            "params": [focal, cx, cy],
            "focal_px": focal,
            "intrinsics_origin": "pnp",
            "num_inliers": direct_inliers,
            "inlier_ratio": direct_ratio,
            "num_pose_inliers": int(mask.sum()),
            "reproj_rmse_px": float(np.sqrt((err**2).mean())) if len(err) else float("nan"),
            "centre_std_m": centre_std,
            "rotation_std_deg": rot_std,
            "focal_std_px": focal_std,
            "depth_spread": spread,
            "distance_m": float(np.median(depth)) if len(depth) else float("nan"),  # to the inliers, along the axis
        }
    )
    reasons = acceptance(rec, cfg, metric=metric, ground_z=ground_z)
    if reasons:
        rec["failure_reason"] = "refused by the acceptance rule: " + "; ".join(reasons)
        rec["status"] = "refused"
    else:
        rec["status"] = "registered"
    return rec


def propagate(
    keeps: dict[str, dict],
    records: dict[str, dict],
    index: PointIndex,
    cfg: RegisterConfig,
    *,
    metric: bool,
    ground_z: float,
) -> int:
    """Joint registration: photos not registered directly, through historic photos that are.

    Archival photos match each other far better than today's frames. For each unregistered photo with
    features in ``keeps`` (from :func:`register_image`), its verified pairwise matches with every registered
    photo carry that photo's PnP inlier tracks (feature -> point3D) over; together with its own direct
    correspondences they go through the same PnP, refinement and acceptance rule. Repeats for
    ``cfg.propagation_rounds`` rounds (a photo registered in one round can anchor others in the next).
    Updates ``records`` and ``keeps`` in place; returns the number of photos newly registered. The record's
    ``provenance`` says ``reached: through historic`` and lists the photos ``via`` which its tracks came.
    """
    added = 0
    for round_no in range(1, cfg.propagation_rounds + 1):
        sources = {
            i: k
            for i, k in keeps.items()
            if records[i]["status"] == "registered"
            and "inlier_q" in k
            and records[i].get("centre_std_m", 0.0) <= cfg.anchor_max_centre_std_m
            and records[i].get("rotation_std_deg", 0.0) <= cfg.anchor_max_rotation_std_deg
        }  # only well-determined poses anchor others: an imprecise pose's inliers hold wrong tracks
        targets = [i for i, k in keeps.items() if records[i]["status"] != "registered" and len(k.get("kp", ()))]
        if not sources or not targets:
            break
        new = 0
        for target in tqdm(targets, desc=f"propagate round {round_no}", unit="img", disable=None):
            t = keeps[target]
            pairs = set(zip(t.get("q", []), t.get("pid", []), strict=True))
            n_direct = len(pairs)
            via = {}
            for source, src in sources.items():
                # only the source's inlier features carry tracks: match against those
                s_kp, s_desc = src["kp"][src["inlier_q"]], src["desc"][src["inlier_q"]]
                ti, si, _ = verified_matches(t["kp"], t["desc"], s_kp, s_desc, cfg)
                carried = [(int(a), int(src["inlier_pid"][b])) for a, b in zip(ti, si, strict=True)]
                if len(carried) >= cfg.min_pair_inliers:
                    via[source] = len(carried)
                    pairs.update(carried)
            if not via:
                continue
            arr = np.array(sorted(pairs))
            rec = {
                k: records[target][k]
                for k in ("width", "height", "feature_scale", "num_features", "num_matches")
                if k in records[target]
            }
            rec["status"] = "failed"
            probe: dict = {}
            rec = solve_pose(
                rec, t["kp"], arr[:, 0], arr[:, 1], index, cfg, metric=metric, ground_z=ground_z, keep=probe
            )
            rec["direct_correspondences"] = n_direct
            rec["via"] = via
            if rec["status"] == "registered":
                # anchoring validated: the photo's own matches to the contemporary model must agree
                support = _direct_support(rec, t, index, cfg)
                rec["direct_inliers"] = support
                if support < cfg.min_direct_inliers_propagated:
                    rec["status"] = "refused"
                    rec["failure_reason"] = (
                        f"refused: only {support} of its direct 2D-3D matches agree with the pose reached through "
                        f"historic photos (need ≥ {cfg.min_direct_inliers_propagated})"
                    )
            if rec["status"] == "registered":
                t.update(probe)
                records[target] = rec
                new += 1
            elif "propagation_failure" not in records[target]:
                records[target]["propagation_failure"] = rec.get("failure_reason")
        added += new
        if new == 0:
            break
    return added


def _direct_support(rec: dict, keep: dict, index: PointIndex, cfg: RegisterConfig) -> int:
    """How many of a photo's direct 2-D/3-D correspondences reproject within ``cfg.max_error_px`` of a pose."""
    q, pid = np.asarray(keep.get("q", []), int), np.asarray(keep.get("pid", []), int)
    if len(q) == 0:
        return 0
    pose = Pose.from_qt(rec["qvec_wxyz"], rec["tvec"])
    f, cx, cy = rec["params"]
    err = _reprojection(pose, f, cx, cy, np.array([index.xyz[p] for p in pid]), keep["kp"][q])
    return int((err <= cfg.max_error_px).sum())


# --------------------------------------------------------------------------- stage


TABLE_COLUMNS = [
    "image_id", "status", "failure_reason", "qw", "qx", "qy", "qz", "tx", "ty", "tz", "frame", "camera_model",
    "width", "height", "params", "focal_px", "intrinsics_origin", "num_features", "num_matches",
    "num_correspondences", "num_inliers", "inlier_ratio", "reproj_rmse_px", "centre_std_m", "rotation_std_deg",
    "provenance", "seconds",
]  # fmt: skip


def to_row(image_id: str, rec: dict, frame: str) -> dict:
    """A registration-table row; a failed or refused image keeps NaN pose columns (no substitute pose)."""
    registered = rec["status"] == "registered"
    q = rec.get("qvec_wxyz") if registered else None
    t = rec.get("tvec") if registered else None
    row = {
        "image_id": image_id,
        "status": "registered" if registered else "failed",
        "failure_reason": rec.get("failure_reason"),
        "qw": q[0] if q else np.nan, "qx": q[1] if q else np.nan,
        "qy": q[2] if q else np.nan, "qz": q[3] if q else np.nan,
        "tx": t[0] if t else np.nan, "ty": t[1] if t else np.nan, "tz": t[2] if t else np.nan,
        "frame": frame,
        "camera_model": rec.get("camera_model") if registered else None,
        "width": rec["width"], "height": rec["height"],
        "params": json.dumps(rec.get("params")) if registered else None,
        "focal_px": rec.get("focal_px", np.nan) if registered else np.nan,
        "intrinsics_origin": rec.get("intrinsics_origin") if registered else None,
        "num_features": rec.get("num_features", 0),
        "num_matches": rec.get("num_matches", 0),
        "num_correspondences": rec.get("num_correspondences", 0),
        "num_inliers": rec.get("num_inliers", 0),
        "inlier_ratio": rec.get("inlier_ratio", np.nan),
        "reproj_rmse_px": rec.get("reproj_rmse_px", np.nan),
        "centre_std_m": rec.get("centre_std_m", np.nan),
        "rotation_std_deg": rec.get("rotation_std_deg", np.nan),
        "provenance": json.dumps(rec.get("provenance", {})),
        "seconds": rec.get("seconds", np.nan),
    }  # fmt: skip
    return row


# build.register.features: SIFT, learned (ALIKED + LightGlue), or SIFT first and learned for what it leaves
FEATURES = ("sift", "aliked-lightglue", "sift+aliked-lightglue")


def register_learned(path, frames, matcher, cfg: RegisterConfig, *, metric: bool, ground_z: float) -> dict:
    """Register one historic photo with learned features (histscene.build.learned); the record as for SIFT."""
    from histscene.build.learned import correspondences

    t0 = time.perf_counter()
    rgb = read_rgb(path)
    h, w = rgb.shape[:2]
    query = matcher.extract(rgb, cfg.learned_max_side)
    rec: dict = {"width": w, "height": h, "status": "failed", "num_features": len(query.kp)}
    rec["feature_scale"] = feature_scale(w, h, cfg.learned_max_side)
    rec["extract_seconds"] = time.perf_counter() - t0
    if len(query.kp) == 0:
        rec["failure_reason"] = "no ALIKED keypoints (blank or featureless image)"
        return rec
    q, xyz, stats = correspondences(query, frames, matcher, cfg)
    rec.update(retrieved_frames=stats["retrieved_frames"], verified_frames=stats["verified_frames"])
    rec["num_matches"] = stats["verified"]
    rec["num_lifted"], rec["lifted_by"] = stats["lifted"], stats["lifted_by"]
    points = SimpleNamespace(xyz=dict(enumerate(xyz)))
    rule = dataclasses.replace(cfg, max_rmse_px=cfg.learned_max_rmse_px)  # learned keypoints, triangulated points
    return solve_pose(rec, query.kp, q, np.arange(len(q)), points, rule, metric=metric, ground_z=ground_z)


def method_description(cfg: RegisterConfig, features: str | None = None) -> str:
    """How a record's pose was sought; ``features``: the path that produced it (default: the config's)."""
    if cfg.naive:
        return "naive SIFT + PnP"
    if (features or cfg.features) == "aliked-lightglue":
        return (
            f"ALIKED + LightGlue with {cfg.learned_top_k} retrieved frames, F-RANSAC, 3-D through the model's "
            "tracks or by triangulation (lifted_by) -> PnP-RANSAC + refinement"
        )
    match = {
        "global": "one index of all model observations",
        "retrieval": f"retrieval of {cfg.retrieval_top_k} frames, pairwise matching + F-RANSAC",
    }.get(cfg.matching, cfg.matching)
    guided = f" -> guided matching ({cfg.guided_radius_px:g} px)" if cfg.guided_rounds else ""
    return f"SIFT ({cfg.preprocess}) -> {match} -> PnP-RANSAC{guided} + refinement"


def _save_keep(path, keep: dict) -> None:
    """A photo's features and PnP inliers (for propagation on a resumed run), written atomically."""
    if "kp" not in keep:
        return
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **{k: np.asarray(v) for k, v in keep.items()})


def _load_keep(path) -> dict | None:
    if not path.exists():
        return None
    try:
        with np.load(path) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError):
        return None  # damaged: the photo takes no part in propagation


def ground_height(model: pycolmap.Reconstruction) -> float:
    """The scene's ground level (ENU z): a low percentile of the sparse points' heights."""
    z = np.array([p.xyz[2] for p in model.points3D.values()])
    return float(np.percentile(z, 2)) if len(z) else 0.0


def run(*, scene: SceneConfig, layout: SceneLayout, overwrite: bool = False) -> dict:
    cfg = scene.build.register
    alignment = read_alignment(layout)
    metric = bool(alignment["metric"])
    frame = "enu" if metric else "model"
    model = load_model(layout, frame="enu")
    manifest = read_manifest(layout, "historic")
    work = layout.registration_work
    work.mkdir(parents=True, exist_ok=True)
    settings = json.dumps({"register": scene.digest("build", "register"), "model": alignment["enu_from_model"]})
    index = None
    ground_z = ground_height(model)
    records = {}
    pending = []
    for row in manifest.itertuples():
        out = work / f"{row.image_id}.json"
        if out.exists() and not overwrite:
            try:
                prev = read_json(out)
                if prev.get("settings") == settings:
                    records[row.image_id] = prev
                    continue
            except ValueError:
                pass  # a damaged partial result is recomputed
        pending.append(row)
    present = [row for row in pending if layout.abs(row.path).exists()]
    if cfg.features not in FEATURES:
        raise ValueError(f"build.register.features {cfg.features!r} must be one of {', '.join(FEATURES)}")
    recon = read_json(layout.reconstruct_report) if layout.reconstruct_report.exists() else {}
    learned_model = recon.get("features") == "aliked-lightglue"
    if learned_model and cfg.features != "sift":
        from histscene.build.learned import features_tag

        built = (recon.get("learned_matching") or {}).get("features_tag")
        if built != features_tag(cfg):
            raise ValueError(
                f"{layout.reconstruct_report}: the model's tracks are learned features {built!r}, but "
                f"build.register asks for {features_tag(cfg)!r} (learned_max_keypoints / learned_max_side): "
                "use the reconstruct stage's settings, or rebuild it"
            )
    learned = cfg.features != "sift" and not cfg.naive
    sift = cfg.features != "aliked-lightglue" and not learned_model  # a learned model has no SIFT tracks
    if learned_model and not learned:
        raise ValueError(
            f"{layout.model_dir}: reconstructed with learned features (build.reconstruct.features), so its tracks "
            "are not SIFT features: register with build.register.features = 'aliked-lightglue' (not naive)"
        )
    if present and learned:
        from histscene.build.learned import ContemporaryFrames, LearnedMatcher, weights_dir

        matcher = LearnedMatcher(cfg)
        log.info(f"register: ALIKED + LightGlue on {matcher.device} (weights in {weights_dir(cfg)})")
        frames = ContemporaryFrames(model, layout, matcher, learned_model=learned_model)
    if present and sift:
        t0 = time.perf_counter()
        index = PointIndex.build(model, layout.database)
        log.info(f"register: index of {len(index.descriptors)} observations built in {time.perf_counter() - t0:.1f} s")
    with _feature_stream([str(layout.abs(r.path)) for r in present] if sift else [], cfg) as features:
        for row in tqdm(pending, desc="register historic", unit="img", disable=None):
            t0 = time.perf_counter()
            path = layout.abs(row.path)
            if not path.exists():
                rec = {"status": "failed", "failure_reason": f"image file {path} is missing", "width": 0, "height": 0}
            else:
                rec = None
                if sift:
                    kp, desc, w, h, extract_s = next(features)
                    keep: dict = {}
                    rec = register_image(None, index, cfg, metric=metric, ground_z=ground_z, keep=keep,
                                         features=(kp, desc), size=(w, h))  # fmt: skip
                    rec["extract_seconds"] = extract_s
                    rec["features"] = "sift"
                    _save_keep(work / f"{row.image_id}.npz", keep)
                if learned and (rec is None or rec["status"] != "registered"):
                    sift_rec = rec
                    rec = register_learned(path, frames, matcher, cfg, metric=metric, ground_z=ground_z)
                    rec["features"] = "aliked-lightglue"
                    if sift_rec is not None:  # what SIFT found first (sift+aliked-lightglue)
                        rec["sift_attempt"] = {k: sift_rec.get(k) for k in ("status", "failure_reason", "num_inliers")}
            rec["seconds"] = time.perf_counter() - t0
            rec["provenance"] = {
                "method": method_description(cfg, rec.get("features")),
                "reached": "direct" if rec["status"] == "registered" else None,
                "pose_frame": frame,
            }
            rec["settings"] = settings
            write_json(work / f"{row.image_id}.json", rec)
            records[row.image_id] = rec
            if rec["status"] != "registered":
                log.debug(f"register: {row.image_id}: {rec.get('failure_reason')}")

    n_propagated = 0
    if cfg.propagate and sift and not cfg.naive and any(r["status"] != "registered" for r in records.values()):
        keeps = {i: k for i in records if (k := _load_keep(work / f"{i}.npz")) is not None}
        if index is None:
            index = PointIndex.build(model, layout.database)
        before = {i: r["status"] for i, r in records.items()}
        t0 = time.perf_counter()
        n_propagated = propagate(keeps, records, index, cfg, metric=metric, ground_z=ground_z)
        for image_id, rec in records.items():
            if before[image_id] != "registered" and rec["status"] == "registered":
                rec["provenance"] = {
                    "method": method_description(cfg) + " + tracks carried over from registered historic photos",
                    "reached": "through historic",
                    "via": rec.get("via", {}),
                    "pose_frame": frame,
                }
                rec["settings"] = settings
                rec["seconds"] = rec.get("seconds", 0.0)
                write_json(work / f"{image_id}.json", rec)
                _save_keep(work / f"{image_id}.npz", keeps[image_id])
        log.info(f"register: {n_propagated} more through other historic photos ({time.perf_counter() - t0:.0f} s)")

    table = pd.DataFrame([to_row(i, r, frame) for i, r in records.items()], columns=TABLE_COLUMNS)
    write_parquet(layout.registration, table)
    n_reg = int((table["status"] == "registered").sum())
    refused = sum(1 for r in records.values() if r["status"] == "refused")
    summary = {
        "historic": len(table),
        "registered": n_reg,
        "refused_by_acceptance_rule": refused,
        "failed": len(table) - n_reg - refused,
        "frame": frame,
        "pose_convention": POSE_CONVENTION,
        "naive": cfg.naive,
        "features": "sift" if cfg.naive else cfg.features,
        "registered_by_features": dict(
            Counter(r.get("features", "sift") for r in records.values() if r["status"] == "registered")
        ),
        "learned_weights": matcher.weights if learned and present else None,
        "through_historic": n_propagated,
        "median_inliers": float(table.loc[table.status == "registered", "num_inliers"].median()) if n_reg else 0.0,
        "median_pose_inliers_after_guided_matching": (
            float(np.median([r.get("num_pose_inliers", 0) for r in records.values() if r["status"] == "registered"]))
            if n_reg
            else 0.0
        ),
    }
    write_json(layout.registration_report, summary)
    log.info(f"register: {n_reg}/{len(table)} historic images registered ({refused} refused by the acceptance rule)")
    return summary


def read_registration(layout: SceneLayout) -> pd.DataFrame:
    if not layout.registration.exists():
        raise FileNotFoundError(f"{layout.registration} is missing: run the register stage first")
    return pd.read_parquet(layout.registration)
