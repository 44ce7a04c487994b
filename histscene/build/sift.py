"""SIFT features of historic photographs: contrast normalisation, extraction, and extraction ahead of matching.

Grey, low-contrast scans lose most SIFT responses without normalisation (CLAHE by default); historic photos get
more resolution and a larger feature budget than the contemporary images (``RegisterConfig``).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor

import cv2
import numpy as np
import pycolmap

from histscene.config import RegisterConfig
from histscene.io import read_grey


def preprocess(grey: np.ndarray, cfg: RegisterConfig) -> np.ndarray:
    """Contrast normalisation of a greyscale uint8 image (H, W) as configured."""
    if cfg.preprocess == "none" or cfg.naive:
        return grey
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
def feature_stream(paths: list[str], cfg: RegisterConfig):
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
