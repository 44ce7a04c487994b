"""Pose-validation diagnostics: pure functions comparing a query image with a render at its pose.

All image arguments are greyscale float arrays (H, W) in [0, 1]; ``mask`` (H, W) bool marks the pixels where
the render has content (the sparse renderer leaves holes). Every score is computed over the mask only and is
NaN when the mask is empty. See docs/VALIDATION.md for the definitions and why they were chosen.
"""

from __future__ import annotations

import cv2
import numpy as np

from histscene.config import DiagnosticsConfig


def to_grey(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) or (H, W) image (uint8 or float in [0, 1]) to grey float32 (H, W) in [0, 1] (Rec. 601 luma)."""
    a = np.asarray(image)
    a = a.astype(np.float32) / 255.0 if a.dtype == np.uint8 else a.astype(np.float32)
    if a.ndim == 3:
        a = a[..., 0] * 0.299 + a[..., 1] * 0.587 + a[..., 2] * 0.114
    return np.clip(a, 0.0, 1.0)


def _gradients(grey: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    g = cv2.GaussianBlur(grey, (0, 0), sigma) if sigma > 0 else grey
    return cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)


def gradient_ncc(query: np.ndarray, render: np.ndarray, mask: np.ndarray, sigma: float = 1.0) -> float:
    """Zero-mean normalised cross-correlation of the two images' gradient magnitudes over ``mask``.

    In [-1, 1]; 1 when the gradient magnitudes are proportional. Magnitudes (not signed gradients) because a
    historic print and a modern render may have opposite contrast at the same edge.
    """
    mask = np.asarray(mask, bool)
    if not mask.any():
        return float("nan")
    a = np.hypot(*_gradients(query, sigma))[mask].astype(np.float64)
    b = np.hypot(*_gradients(render, sigma))[mask].astype(np.float64)
    a -= a.mean()
    b -= b.mean()
    denom = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / denom) if denom > 0 else float("nan")


def canny_edges(grey: np.ndarray, config: DiagnosticsConfig) -> np.ndarray:
    """Canny edges (H, W) bool with quantile thresholds (scikit-image)."""
    from skimage.feature import canny

    return canny(
        grey,
        sigma=config.canny_sigma,
        low_threshold=config.canny_low_quantile,
        high_threshold=config.canny_high_quantile,
        use_quantiles=True,
    )


def edge_tolerance_px(width: int, height: int, config: DiagnosticsConfig) -> float:
    """The edge matching tolerance (px) for an image of that size."""
    return max(config.edge_tolerance_min_px, config.edge_tolerance_frac * float(np.hypot(width, height)))


def edge_f1(query_edges: np.ndarray, render_edges: np.ndarray, mask: np.ndarray, tolerance_px: float) -> dict:
    """Precision, recall and F1 of render edges against query edges, matched within ``tolerance_px``.

    Precision: share of render edge pixels within the tolerance of a query edge; recall: share of query edge
    pixels (inside ``mask``) within the tolerance of a render edge. A one-to-many match (distance transform),
    as in the usual boundary benchmarks' relaxed form. NaN where there are no edges to score.
    """
    mask = np.asarray(mask, bool)
    q = np.asarray(query_edges, bool) & mask
    r = np.asarray(render_edges, bool) & mask
    if not q.any() or not r.any():
        return {"precision": float("nan"), "recall": float("nan"), "f1": float("nan")}
    dist_to_q = cv2.distanceTransform((~q).astype(np.uint8), cv2.DIST_L2, 3)
    dist_to_r = cv2.distanceTransform((~r).astype(np.uint8), cv2.DIST_L2, 3)
    precision = float((dist_to_q[r] <= tolerance_px).mean())
    recall = float((dist_to_r[q] <= tolerance_px).mean())
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {"precision": precision, "recall": recall, "f1": float(f1)}


def grey_ssim(query: np.ndarray, render: np.ndarray, mask: np.ndarray) -> float:
    """Mean structural similarity (scikit-image, 7x7 window, data range 1) of two greys over ``mask``."""
    from skimage.metrics import structural_similarity

    mask = np.asarray(mask, bool)
    if not mask.any():
        return float("nan")
    _, smap = structural_similarity(query, render, data_range=1.0, full=True)
    return float(smap[mask].mean())


def image_diagnostics(query_grey: np.ndarray, render_grey: np.ndarray, opacity: np.ndarray, config) -> dict:
    """All image diagnostics for one query / render pair (same size, grey float (H, W) in [0, 1]).

    Returns grad_ncc, edge_precision, edge_recall, edge_f1, ssim_grey, render_coverage (share of pixels with
    render content) and edge_tolerance_px. Scores are NaN when the coverage is below ``config.min_coverage``.
    """
    h, w = query_grey.shape
    if config.render_smooth_sigma_px > 0:  # splat boundaries are edges of the renderer, not of the scene
        render_grey = cv2.GaussianBlur(render_grey, (0, 0), config.render_smooth_sigma_px)
    mask = np.asarray(opacity) >= 0.5
    coverage = float(mask.mean())
    tol = edge_tolerance_px(w, h, config)
    out = {"render_coverage": coverage, "edge_tolerance_px": tol}
    if coverage < config.min_coverage:
        nan = float("nan")
        return out | {"grad_ncc": nan, "edge_precision": nan, "edge_recall": nan, "edge_f1": nan, "ssim_grey": nan}
    # Edges of the query are not searched outside the render's support; erode so the render's own border
    # (where content stops) does not count as an edge to match.
    inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    ef = edge_f1(canny_edges(query_grey, config), canny_edges(render_grey, config), inner, tol)
    return out | {
        "grad_ncc": gradient_ncc(query_grey, render_grey, inner, config.blur_sigma_px),
        "edge_precision": ef["precision"],
        "edge_recall": ef["recall"],
        "edge_f1": ef["f1"],
        "ssim_grey": grey_ssim(query_grey, render_grey, mask),
    }


def reprojection_stats(
    camera, pose, points_xyz: np.ndarray, observed_xy: np.ndarray | None = None, observed_xyz=None
) -> dict:
    """Sparse points in view and the mean reprojection error of observed points.

    ``camera``: a pycolmap.Camera (full-resolution, with its distortion); ``pose``: cam_from_world Pose;
    ``points_xyz`` (N, 3) all model points. ``observed_xy`` (M, 2) px and ``observed_xyz`` (M, 3): keypoints of
    this image and the 3D points they observe (its track entries), or None. The error is the distance (px,
    full resolution) between each observed keypoint and the projection of its 3D point at ``pose``.
    """
    uv, ok = project(camera, pose, points_xyz)
    out = {"num_points_in_view": int(ok.sum()), "reproj_error_px": float("nan"), "reproj_num_observed": 0}
    if observed_xy is not None and len(observed_xy):
        uv_o, ok_o = project(camera, pose, observed_xyz, require_inside=False)
        if ok_o.any():
            err = np.linalg.norm(uv_o[ok_o] - np.asarray(observed_xy, float)[ok_o], axis=1)
            out["reproj_error_px"] = float(err.mean())
            out["reproj_num_observed"] = int(ok_o.sum())
    return out


def project(camera, pose, xyz: np.ndarray, require_inside: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Project world points (N, 3) through cam_from_world ``pose`` and a pycolmap camera.

    Returns pixel coordinates (N, 2) (NaN where invalid) and a bool mask (N,) of points in front of the camera
    and, when ``require_inside``, inside the image.
    """
    xyz = np.asarray(xyz, float).reshape(-1, 3)
    cam = pose.transform(xyz)
    ok = cam[:, 2] > 1e-6
    uv = np.full((len(xyz), 2), np.nan)
    if ok.any():
        uv[ok] = np.asarray(camera.img_from_cam(cam[ok]), float).reshape(-1, 2)
    ok &= np.isfinite(uv).all(axis=1)
    if require_inside:
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    return uv, ok
