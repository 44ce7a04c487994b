"""Pose from scored candidate rays (paper Eq. 7, METHOD.md "Pose recovery").

Direction convention (histscene.neural.rays): a ray is ``(o_j, u_j)`` with ``u_j`` pointing from the surface
point ``o_j`` towards where a camera could be, so the camera lies on the *forward* half-line ``o_j + s u_j``,
``s > 0``, and looks along ``-u_j``.

- Rays: the top-k by score, one per origin (the best-scoring ray of each surface point).
- Centre: the weighted least-squares point nearest to the rays' lines,
  ``t = (sum_j w_j (I - u_j u_j^T))^-1 sum_j w_j (I - u_j u_j^T) o_j``, ``w_j`` = the ray scores; rays with the
  centre behind them (``(t - o_j) . u_j <= 0``) get weight 0 and the system is solved again until no weight
  changes.
- Rotation: optical axis ``f = -normalize(sum_j w_j u_j)``; with ``g`` the training cameras' mean image-down
  direction, ``x = normalize(g x f)``, ``y = f x x``, world_from_cam = ``[x | y | f]`` (OpenCV axes). This
  assumes **no roll** (the image's down axis lies in the plane of ``g`` and ``f``) and that the scene is
  centred in view (the mean ray is the optical axis); benchmark/bench_localise.py measures both on the demo.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from histscene.geometry import Pose


@dataclass(frozen=True, kw_only=True)
class RayPose:
    """The pose recovered from a ray bundle, or why none was."""

    pose: Pose | None  # cam_from_world (scene ENU metres, OpenCV axes); None: failed
    reason: str | None  # why it failed
    rays: np.ndarray  # (k,) int: indices of the rays used (top-k, one per origin)
    weights: np.ndarray  # (k,) final weights (0 for rays with the centre behind them)
    iterations: int  # least-squares solves


def top_rays(scores: np.ndarray, origins: np.ndarray, k: int) -> np.ndarray:
    """Indices (<= k,) of the best-scoring rays, keeping only the best ray of each distinct origin.

    scores (N,), origins (N, 3)."""
    order = np.argsort(-np.asarray(scores), kind="stable")
    _, first = np.unique(np.asarray(origins)[order], axis=0, return_index=True)
    keep = order[np.sort(first)]  # best ray per origin, in score order
    return keep[:k]


def weighted_centre(origins: np.ndarray, directions: np.ndarray, weights: np.ndarray) -> np.ndarray | None:
    """The point (3,) minimising ``sum_j w_j dist(point, line_j)^2``; None when the lines do not fix it.

    origins, unit directions (k, 3); weights (k,) >= 0."""
    proj = np.eye(3)[None] - directions[:, :, None] * directions[:, None, :]  # (k, 3, 3)
    a = np.einsum("k,kij->ij", weights, proj)
    b = np.einsum("k,kij,kj->i", weights, proj, origins)
    if np.linalg.cond(a) > 1e8:
        return None
    return np.linalg.solve(a, b)


def no_roll_rotation(axis: np.ndarray, down: np.ndarray) -> np.ndarray | None:
    """cam_from_world rotation (3, 3) of a camera looking along unit ``axis`` whose image-down axis lies in the
    plane of ``axis`` and the world ``down`` (no roll); None when the two are parallel."""
    f = np.asarray(axis, float) / np.linalg.norm(axis)
    x = np.cross(np.asarray(down, float), f)
    if np.linalg.norm(x) < 1e-9:
        return None
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    return np.stack([x, y, f], axis=1).T


def pose_from_rays(
    origins: np.ndarray,
    directions: np.ndarray,
    scores: np.ndarray,
    down: np.ndarray,
    *,
    k: int,
    max_iterations: int = 10,
) -> RayPose:
    """Camera pose from N scored rays: origins (N, 3) ENU m, unit u (N, 3) (towards the camera), scores (N,),
    ``down`` (3,) the training cameras' mean image-down direction. See the module docstring."""
    idx = top_rays(scores, origins, k)
    o = np.asarray(origins, float)[idx]
    u = np.asarray(directions, float)[idx]
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    w = np.maximum(np.asarray(scores, float)[idx], 0.0)
    centre, it = None, 0
    for it in range(1, max_iterations + 1):
        if np.count_nonzero(w) < 2:
            return RayPose(pose=None, reason=f"{np.count_nonzero(w)} ray(s) with the centre in front", rays=idx,
                           weights=w, iterations=it)  # fmt: skip
        centre = weighted_centre(o, u, w)
        if centre is None:
            return RayPose(pose=None, reason="the top rays are (nearly) parallel: no centre", rays=idx, weights=w,
                           iterations=it)  # fmt: skip
        ahead = ((centre - o) * u).sum(1) > 0
        new_w = np.where(ahead, w, 0.0)
        if np.array_equal(new_w, w):
            break
        w = new_w
    mean = (w[:, None] * u).sum(0)
    r = no_roll_rotation(-mean, down) if np.linalg.norm(mean) > 1e-12 else None
    if r is None:
        return RayPose(pose=None, reason="no optical axis (mean ray zero or along the down vector)", rays=idx,
                       weights=w, iterations=it)  # fmt: skip
    return RayPose(pose=Pose.from_centre(r, centre), reason=None, rays=idx, weights=w, iterations=it)
