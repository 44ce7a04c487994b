"""Register side of the learned features: a historic photo's learned matches lifted to 3-D, through the model's
tracks (a model reconstructed from these features) or by triangulation from the contemporary frames' poses."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pycolmap
from tqdm import tqdm

from histscene.build.learned.matcher import Features, LearnedMatcher, cached_features, mutual_neighbours, verified_match
from histscene.build.rigs import duplicate_primary
from histscene.config import RegisterConfig
from histscene.geometry import Pose, pose_from_rigid3d
from histscene.layout import SceneLayout


def triangulate(
    obs: list[tuple[np.ndarray, np.ndarray]], *, min_angle_deg: float, max_error_px: float, focal_px: list[float]
) -> np.ndarray | None:
    """A 3-D point from observations [(P (3, 4) cam_from_world, normalised image point (2,))], or None.

    The pair with the widest angle between its rays is triangulated (linear DLT); the point is kept when that
    angle is ≥ ``min_angle_deg``, it lies in front of every camera, and it reprojects within ``max_error_px``
    (normalised error × that camera's focal length) in every observation.
    """
    centres, rays = [], []
    for p, x in obs:
        r, t = p[:, :3], p[:, 3]
        centres.append(-r.T @ t)
        d = r.T @ np.r_[x, 1.0]
        rays.append(d / np.linalg.norm(d))
    best, pair = 0.0, None
    for i in range(len(obs)):
        for j in range(i + 1, len(obs)):
            if np.linalg.norm(centres[i] - centres[j]) < 1e-3:
                continue  # one panorama: no baseline
            ang = np.degrees(np.arccos(np.clip(rays[i] @ rays[j], -1, 1)))
            if ang > best:
                best, pair = ang, (i, j)
    if pair is None or best < min_angle_deg:
        return None
    a = []
    for k in pair:
        p, x = obs[k]
        a += [x[0] * p[2] - p[0], x[1] * p[2] - p[1]]
    _, _, vt = np.linalg.svd(np.array(a))
    if abs(vt[-1, 3]) < 1e-12:
        return None
    xyz = vt[-1, :3] / vt[-1, 3]
    for (p, x), f in zip(obs, focal_px, strict=True):
        c = p[:, :3] @ xyz + p[:, 3]
        if c[2] <= 0 or f * np.linalg.norm(c[:2] / c[2] - x) > max_error_px:
            return None
    return xyz


class ContemporaryFrames:
    """The posed contemporary frames of the model with their ALIKED features (computed once, cached on disk)."""

    def __init__(
        self, model: pycolmap.Reconstruction, layout: SceneLayout, matcher: LearnedMatcher, *, learned_model: bool
    ) -> None:
        self.model = model
        manifest_path = layout.manifest("contemporary")
        dups = {}
        if manifest_path.exists():
            dups = duplicate_primary(pd.read_parquet(manifest_path, columns=["path", "sha256"]))
        posed = {im.name for im in model.images.values() if im.has_pose}
        # a byte-identical frame whose primary is posed adds nothing: the primary carries the matches
        self.ids = [
            i for i in sorted(model.images)
            if model.images[i].name in posed and dups.get(model.images[i].name) not in posed
        ]  # fmt: skip
        self.features: dict[int, Features] = {}
        # per frame: the point3D id of each learned keypoint (-1: none), when the model's points come from these
        # very features (a model reconstructed with build.reconstruct.features = "aliked-lightglue")
        self.point_ids: dict[int, np.ndarray] = {}
        for image_id in tqdm(self.ids, desc="learned features (contemporary)", unit="img", disable=None):
            image = model.images[image_id]
            f = cached_features(layout, image.name, matcher)
            self.features[image_id] = f
            if learned_model and image.num_points2D() == len(f.kp):
                self.point_ids[image_id] = np.array(
                    [p.point3D_id if p.has_point3D() else -1 for p in image.points2D], dtype=np.int64
                )

    def covisible(self, image_id: int, k: int) -> list[int]:
        """Up to ``k`` frames (of ``ids``) sharing most model points with ``image_id``, at another camera centre."""
        if not hasattr(self, "_points"):
            self._points = {
                i: {p.point3D_id for p in self.model.images[i].points2D if p.has_point3D()} for i in self.ids
            }
            self._centres = {i: self.model.images[i].projection_center() for i in self.ids}
        mine = self._points.get(image_id, set())
        shared = {
            j: len(mine & pts)
            for j, pts in self._points.items()
            if j != image_id and np.linalg.norm(self._centres[j] - self._centres[image_id]) > 1.0
        }
        return [j for j in sorted(shared, key=lambda j: (-shared[j], j))[:k] if shared[j] > 0]

    def projection(self, image_id: int) -> tuple[np.ndarray, pycolmap.Camera]:
        image = self.model.images[image_id]
        pose: Pose = pose_from_rigid3d(image.cam_from_world())
        return np.c_[pose.rotation, pose.translation], self.model.cameras[image.camera_id]


def correspondences(
    query: Features, frames: ContemporaryFrames, matcher: LearnedMatcher, cfg: RegisterConfig
) -> tuple[np.ndarray, np.ndarray, dict]:
    """2-D/3-D correspondences of a historic photo: (query keypoint indices (K,), points (K, 3) ENU, stats)."""
    scores = {i: mutual_neighbours(query.desc, frames.features[i].desc) for i in frames.ids}
    top = sorted(scores, key=lambda i: (-scores[i], i))[: cfg.learned.top_k]
    per_kp: dict[int, list[tuple[int, int]]] = {}  # query keypoint -> [(frame, frame keypoint)]
    stats = {"retrieved_frames": len(top), "matched_frames": 0, "verified_frames": 0, "matches": 0, "verified": 0}
    queue, done, verified = list(top), set(), []
    # lifting through the model's tracks needs no second view; triangulation does
    rounds_left = 0 if frames.point_ids else cfg.learned.covisible_rounds
    grown: set[int] = set()  # verified frames whose covisible frames are queued
    enough = cfg.learned.enough_frames
    stats["covisible_frames"] = 0
    while True:
        fresh = [i for i in verified if i not in grown]
        if rounds_left and fresh and (not queue or len(verified) >= cfg.learned.covisible_after):
            # triangulation needs a second view with a baseline: the model's best covisible frames at other
            # positions, of the frames verified so far (retrieval alone often finds one panorama only)
            rounds_left -= 1
            grown.update(fresh)
            extra = list(dict.fromkeys(
                j for i in fresh for j in frames.covisible(i, cfg.learned.covisible_frames) if j not in done
            ))  # fmt: skip
            queue = extra + [j for j in queue if j not in extra]
            stats["covisible_frames"] += len(extra)
        if not queue or (enough and len(verified) >= enough and (grown or frames.point_ids)):
            break
        image_id = queue.pop(0)
        if image_id in done:
            continue
        done.add(image_id)
        f = frames.features[image_id]
        raw, m = verified_match(matcher, query, f, cfg.verify_max_error_px)
        stats["matched_frames"] += 1
        stats["matches"] += raw
        if len(m) < cfg.learned.min_pair_inliers:
            continue
        verified.append(image_id)
        stats["verified_frames"] += 1
        stats["verified"] += len(m)
        for a, b in m:
            per_kp.setdefault(int(a), []).append((image_id, int(b)))
    q, xyz = [], []
    if frames.point_ids:  # the model's points are tracks of these features: lift each match through its track
        for a, seen in per_kp.items():
            votes: dict[int, int] = {}
            for image_id, b in seen:
                pid = frames.point_ids[image_id][b] if image_id in frames.point_ids else -1
                if pid >= 0:
                    votes[int(pid)] = votes.get(int(pid), 0) + 1
            if votes:
                q.append(a)
                xyz.append(frames.model.points3D[max(votes, key=lambda k: (votes[k], -k))].xyz)
        stats["lifted_by"] = "model tracks"
        stats["lifted"] = len(q)
        return np.array(q, int), np.array(xyz, float).reshape(-1, 3), stats
    cache: dict[int, tuple[np.ndarray, pycolmap.Camera]] = {}
    for a, seen in per_kp.items():
        if len({i for i, _ in seen}) < 2:
            continue
        obs, focals = [], []
        for image_id, b in seen:
            uv = frames.features[image_id].kp[b]
            if image_id not in cache:
                cache[image_id] = frames.projection(image_id)
            p, camera = cache[image_id]
            obs.append((p, np.asarray(camera.cam_from_img(uv.reshape(1, 2)), float).reshape(2)))
            focals.append(float(camera.mean_focal_length()))
        x = triangulate(obs, min_angle_deg=cfg.learned.min_angle_deg, max_error_px=cfg.verify_max_error_px,
                        focal_px=focals)  # fmt: skip
        if x is not None:
            q.append(a)
            xyz.append(x)
    stats["lifted_by"] = "triangulation from the frames' poses"
    stats["lifted"] = len(q)
    return np.array(q, int), np.array(xyz, float).reshape(-1, 3), stats
