"""ALIKED keypoints matched by LightGlue (kornia's models), loaded from checkpoint files; the features' disk cache."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from histscene.build.learned.weights import LEARNED_FILES, WEIGHT_FILES, published, weight_paths
from histscene.build.matching import fundamental_inliers
from histscene.config import RegisterConfig
from histscene.features.base import CheckpointMismatch
from histscene.io import read_rgb, sha256_file
from histscene.layout import SceneLayout, atomic_path

log = logging.getLogger("histscene.build.learned")


@dataclass
class Features:
    kp: np.ndarray  # (N, 2) px in the original image, COLMAP's convention (the first pixel's centre at 0.5)
    desc: np.ndarray  # (N, 128) float32, L2-normalised
    size: tuple[int, int]  # (width, height) of the original image


class LearnedMatcher:
    """ALIKED-n16 + LightGlue, loaded from checkpoint files (every parameter must be in them)."""

    def __init__(self, cfg: RegisterConfig) -> None:
        import kornia.feature as KF
        import torch

        from histscene.neural.train import pick_device

        paths = weight_paths(cfg)
        self.torch = torch
        self.device = pick_device(None if cfg.learned.device == "auto" else cfg.learned.device)
        self.cfg = cfg
        self.extractor = KF.ALIKED(
            model_name="aliked-n16", max_num_keypoints=cfg.learned.max_keypoints, detection_threshold=0.0
        )
        self.matcher = KF.LightGlue(features=None, input_dim=128)
        for name, net in (("extractor", self.extractor), ("matcher", self.matcher)):
            try:
                state = torch.load(paths[name], map_location="cpu", weights_only=True)
                got = net.load_state_dict(state, strict=False)
            except Exception as exc:  # a truncated or foreign file
                raise CheckpointMismatch(
                    f"{paths[name]}: not a {WEIGHT_FILES[name]} checkpoint (sha256 {sha256_file(paths[name])}; the "
                    f"published file's is {LEARNED_FILES[name].sha256}; reinstall with `histscene weights`): {exc}"
                ) from exc
            # every parameter must come from the file; only buffers derived from them may be absent
            derived = {n for n, _ in net.named_buffers()}
            missing = [k for k in got.missing_keys if k not in derived]
            if missing or got.unexpected_keys:
                raise CheckpointMismatch(
                    f"{paths[name]}: not a {WEIGHT_FILES[name]} checkpoint (sha256 {sha256_file(paths[name])}; the "
                    f"published file's is {LEARNED_FILES[name].sha256}; reinstall with `histscene weights`): missing "
                    f"{missing[:3]}, unexpected {list(got.unexpected_keys)[:3]}"
                )
            net.eval().to(self.device)
        self.weights = {}
        for path in paths.values():
            digest = sha256_file(path)
            is_published = published(path, digest)
            if not is_published:
                log.warning(f"{path}: not the published {path.name} (sha256 {digest[:12]}…); results say so")
            self.weights[path.name] = {"path": str(path), "sha256": digest, "published": is_published}

    def extract(self, rgb: np.ndarray, max_side: int) -> Features:
        """ALIKED features of an RGB uint8 image, downscaled so that its long side is at most ``max_side``."""
        h, w = rgb.shape[:2]
        s = min(1.0, max_side / max(h, w))
        img = cv2.resize(rgb, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA) if s < 1 else rgb
        t = self.torch.from_numpy(np.array(img, np.uint8)).permute(2, 0, 1)[None].float().div(255).to(self.device)
        with self.torch.inference_mode():
            f = self.extractor(t)[0]
        scale = np.array([w / img.shape[1], h / img.shape[0]])
        # kornia: pixel centres at integers; COLMAP (the model's cameras, PnP): the first centre at 0.5
        kp = (f.keypoints.cpu().numpy().astype(np.float64) + 0.5) * scale
        return Features(kp, f.descriptors.cpu().numpy().astype(np.float32), (w, h))

    def match(self, a: Features, b: Features) -> np.ndarray:
        """LightGlue matches (M, 2) of keypoint indices a -> b."""
        if len(a.kp) < 2 or len(b.kp) < 2:
            return np.zeros((0, 2), int)
        t = self.torch

        def side(f: Features) -> dict:
            return {
                "keypoints": t.from_numpy(f.kp).float()[None].to(self.device),
                "descriptors": t.from_numpy(f.desc)[None].to(self.device),
                "image_size": t.tensor([f.size], dtype=t.float32, device=self.device),
            }

        with t.inference_mode():
            out = self.matcher({"image0": side(a), "image1": side(b)})
        return out["matches"][0].cpu().numpy().astype(int)


def verified_match(matcher, a: Features, b: Features, max_error_px: float) -> tuple[int, np.ndarray]:
    """``matcher.match(a, b)``: (its match count, the (M, 2) matches that fit one fundamental matrix (MAGSAC))."""
    m = matcher.match(a, b)
    if len(m) < 8:
        return len(m), m[:0]
    inliers = fundamental_inliers(a.kp[m[:, 0]], b.kp[m[:, 1]], max_error_px, confidence=0.999)
    return len(m), (m[inliers] if inliers is not None else m[:0])


def learned_pair_match(matcher, cfg: RegisterConfig):
    """LightGlue + fundamental-matrix RANSAC between two historic photos' saved ALIKED features (``kp``, ``desc``,
    ``size``), as a ``pair_match(keep_a, keep_b) -> (K, 2)`` for :func:`histscene.build.joint_pairs.match_historic`:
    empty unless ≥ ``joint.min_pair_inliers`` verified matches that are ≥ ``joint.min_pair_inlier_ratio`` of
    LightGlue's."""
    jc = cfg.joint

    def features(keep: dict) -> Features:
        return Features(np.asarray(keep["kp"], np.float64), np.asarray(keep["desc"], np.float32),
                        tuple(int(v) for v in keep["size"]))  # fmt: skip

    def pair_match(ka: dict, kb: dict) -> np.ndarray:
        raw, m = verified_match(matcher, features(ka), features(kb), cfg.verify_max_error_px)
        if len(m) < jc.min_pair_inliers or len(m) < jc.min_pair_inlier_ratio * raw:
            return np.zeros((0, 2), int)
        return np.asarray(m, int)

    return pair_match


def mutual_neighbours(a: np.ndarray, b: np.ndarray, min_similarity: float = 0.75) -> int:
    """Number of mutual nearest neighbours between two sets of L2-normalised descriptors a (N, D), b (M, D) whose
    cosine similarity is at least ``min_similarity`` (retrieval score; ``kornia.feature.match_mnn``)."""
    if len(a) == 0 or len(b) == 0:
        return 0
    import kornia.feature as KF
    import torch

    dist, _ = KF.match_mnn(torch.from_numpy(np.ascontiguousarray(a)), torch.from_numpy(np.ascontiguousarray(b)))
    return int((dist[:, 0] <= np.sqrt(2.0 - 2.0 * min_similarity)).sum())  # unit vectors: |a-b|² = 2 - 2 a·b


def features_tag(cfg: RegisterConfig) -> str:
    """What makes two runs' learned features the same: extractor, keypoint budget, image size."""
    return f"aliked-n16/{cfg.learned.max_keypoints}/{cfg.learned.max_side}"


def cached_features(layout: SceneLayout, name: str, matcher: LearnedMatcher) -> Features:
    """ALIKED features of the scene image ``name`` (path relative to the scene folder), cached on disk."""
    tag = features_tag(matcher.cfg)
    path = layout.learned_features / f"{Path(name).stem}.npz"
    f = _load_features(path, tag)
    if f is None:
        f = matcher.extract(read_rgb(layout.abs(name)), matcher.cfg.learned.max_side)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, kp=f.kp, desc=f.desc, size=np.array(f.size), tag=np.array(tag))
    return f


def _load_features(path: Path, tag: str) -> Features | None:
    if not path.exists():
        return None
    try:
        with np.load(path) as d:
            if str(d["tag"]) != tag:
                return None
            return Features(d["kp"], d["desc"], tuple(int(v) for v in d["size"]))
    except (OSError, ValueError, KeyError):
        return None  # damaged: recomputed
