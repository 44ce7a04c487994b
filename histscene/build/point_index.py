"""The 2-D/3-D point index of the register stage: the descriptors of every model observation, labelled with their
3-D points, and the three ways a historic photo's features find 3-D points through it (one FLANN index over all
observations, retrieval + pairwise matching, guided matching around a pose)."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import pycolmap
from scipy.spatial import cKDTree

from histscene.build.matching import verified_matches
from histscene.config import RegisterConfig
from histscene.geometry import Pose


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
