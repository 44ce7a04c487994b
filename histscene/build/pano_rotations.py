"""Rotations, focal lengths and headings of panorama frames from the pure-rotation homographies between siblings.

Frames cut from one panorama share a camera centre: the homography ``H`` between two of them is ``K_b R K_a⁻¹``,
so ``K⁻¹ H K`` must be a rotation. That gives each frame's focal length (:func:`focal_from_rotation`), the
relative rotations of a panorama's frames (averaged by :func:`panorama_rotations`, the vertical from the axis
they turn about, the yaw fitted to the recorded headings) and the heading of a frame without one.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pycolmap
from scipy.spatial.transform import Rotation

from histscene.build.rigs import cam_from_enu_heading, duplicate_primary, pano_groups
from histscene.geometry import rotation_angle_deg


def _rotation_defect(h: np.ndarray, f: float, c: np.ndarray) -> float:
    """How far ``K⁻¹ H K`` (scaled to unit determinant) is from a rotation (Frobenius norm of M Mᵀ − I)."""
    k = np.array([[f, 0, c[0]], [0, f, c[1]], [0, 0, 1.0]])
    m = np.linalg.inv(k) @ h @ k
    det = np.linalg.det(m)
    if not np.isfinite(det) or abs(det) < 1e-12:
        return np.inf
    m = m / np.cbrt(det)
    return float(np.linalg.norm(m @ m.T - np.eye(3)))


def focal_from_rotation(h: np.ndarray, width: int, height: int, *, lo: float = 0.2, hi: float = 5.0) -> float:
    """Focal length (px) that makes the pure-rotation homography ``h`` (3, 3; pixels) a rotation.

    Searched on a log grid between ``lo`` and ``hi`` × max(width, height), principal point at the centre,
    then refined by golden-section search. Returns NaN when the best fit is not a rotation (defect > 0.05)
    or lies on the search boundary.
    """
    c = np.array([width / 2.0, height / 2.0])
    size = max(width, height)
    grid = size * np.geomspace(lo, hi, 80)
    costs = np.array([_rotation_defect(h, f, c) for f in grid])
    i = int(np.argmin(costs))
    if i in (0, len(grid) - 1) or not np.isfinite(costs[i]):
        return float("nan")
    a, b = grid[i - 1], grid[i + 1]
    g = (np.sqrt(5) - 1) / 2
    for _ in range(40):
        x1, x2 = b - g * (b - a), a + g * (b - a)
        if _rotation_defect(h, x1, c) < _rotation_defect(h, x2, c):
            b = x2
        else:
            a = x1
    f = (a + b) / 2
    return float(f) if _rotation_defect(h, f, c) < 0.05 else float("nan")


def nearest_rotation(m: np.ndarray) -> tuple[np.ndarray, float]:
    """The rotation (3, 3) nearest to ``m`` (3, 3; any scale or sign) and how far ``m`` is from a scaled
    rotation: the ratio of its largest to its smallest singular value (1 for a rotation)."""
    u, sv, vt = np.linalg.svd(m)
    r = u @ vt
    if np.linalg.det(r) < 0:
        r = -r
    return r, float(sv[0] / sv[2]) if sv[2] > 0 else float("inf")


def panorama_rotations(
    edges: dict[tuple[str, str], tuple[np.ndarray, int]],
    recorded: dict[str, np.ndarray],
    *,
    max_residual_deg: float = 3.0,
    sweeps: int = 30,
) -> tuple[dict[str, np.ndarray], dict]:
    """cam_from_enu (3, 3) of the frames of one panorama, from the relative rotations of its sibling pairs.

    ``edges``: (a, b) -> (b_from_a rotation (3, 3), weight: homography inliers); ``recorded``: frame ->
    cam_from_enu of its recorded heading (level camera). The frames connected by edges are rotated relative
    to each other by a maximum-weight spanning tree, then refined by weighted chordal averaging over every
    edge (Gauss-Seidel sweeps, the tree's root fixed); while an edge disagrees with the result by more than
    ``max_residual_deg``, the worst is dropped and the frames solved again. Each component with at least one
    recorded frame is put into ENU as a whole (``_root_from_enu``: the vertical from the axis its frames turn
    about, the yaw from the recorded headings); components without one are left out. Returns (rotations,
    diagnostics).
    """
    edges = dict(edges)
    dropped = 0
    while True:
        nodes = sorted({n for e in edges for n in e})
        adj: dict[str, list[tuple[str, np.ndarray, int]]] = {n: [] for n in nodes}
        for (a, b), (r_ba, w) in edges.items():
            adj[a].append((b, r_ba, w))  # x_b = r_ba x_a
            adj[b].append((a, r_ba.T, w))
        rel: dict[str, np.ndarray] = {}  # cam_from_root within each component
        component: dict[str, str] = {}
        for start in sorted(nodes, key=lambda n: (-sum(w for _, _, w in adj[n]), n)):
            if start in rel:
                continue
            rel[start], component[start] = np.eye(3), start
            frontier = [(w, start, b, r) for b, r, w in adj[start]]
            while frontier:  # Prim: the heaviest edge out of the tree next
                frontier.sort(key=lambda e: (e[0], e[2]))
                w, a, b, r = frontier.pop()
                if b in rel:
                    continue
                rel[b], component[b] = r @ rel[a], start
                frontier += [(w2, b, c, r2) for c, r2, w2 in adj[b] if c not in rel]
            for _ in range(sweeps):
                for n in sorted(m for m in rel if component[m] == start and m != start):
                    acc = sum(w * (r.T @ rel[m]) for m, r, w in adj[n])  # n_from_m = (m_from_n)ᵀ
                    rel[n] = nearest_rotation(acc)[0]
        residual = {e: float(rotation_angle_deg(r_ba @ rel[e[0]], rel[e[1]])) for e, (r_ba, _) in edges.items()}
        worst = max(residual, key=residual.get, default=None)
        if worst is None or residual[worst] <= max_residual_deg:
            break
        del edges[worst]
        dropped += 1
    out: dict[str, np.ndarray] = {}
    pitch: list[float] = []
    for root in sorted(set(component.values())):
        members = [n for n in rel if component[n] == root]
        known = [n for n in members if n in recorded]
        if not known:
            continue
        g = _root_from_enu(rel, members, known, recorded)
        out.update({n: rel[n] @ g for n in members})
        # elevation of the optical axis (camera z) above the horizon, in degrees
        pitch += [float(np.degrees(np.arcsin(np.clip(out[n][2, 2], -1, 1)))) for n in members]
    change = [float(rotation_angle_deg(out[n], recorded[n])) for n in out if n in recorded]
    diag = {
        "pairs": len(edges),
        "pairs_dropped": dropped,
        "pair_residual_deg_max": round(max(residual.values(), default=0.0), 3),
        "frames": len(out),
        "change_from_recorded_deg": [round(c, 2) for c in change],
        "elevation_deg": [round(p, 2) for p in pitch],
    }
    return out, diag


def _root_from_enu(
    rel: dict[str, np.ndarray], members: list[str], known: list[str], recorded: dict[str, np.ndarray]
) -> np.ndarray:
    """The rotation ``g`` (root camera from ENU) that puts a panorama's frames ``rel`` (cam_from_root) into ENU.

    Frames cut from one panorama at several headings turn about the world's vertical, so the axis of their
    relative rotations is the vertical in the root camera (whatever pitch the frames were cut at): ``g`` maps
    ENU up onto it, and its yaw is the least-squares fit to the recorded headings. With no such axis (all frames
    at about one heading) it is the chordal mean of ``rel[n]ᵀ recorded[n]``.
    """
    axes = []
    for n in members:
        rv = Rotation.from_matrix(rel[n]).as_rotvec()  # cam_n_from_root: its axis in root-camera coordinates
        angle = np.linalg.norm(rv)
        if angle > np.radians(20):
            axes.append(rv / angle * np.sin(angle / 2))
    mean = nearest_rotation(sum(rel[n].T @ recorded[n] for n in known))[0]
    if len(axes) < 2:
        return mean
    ref_up = mean @ np.array([0.0, 0.0, 1.0])  # ENU up in the root camera by the recorded headings (level)
    up = sum(a if a @ ref_up >= 0 else -a for a in axes)
    up /= np.linalg.norm(up)
    # g0: any rotation with g0 @ e_up = up; then g = g0 @ R_z(psi), psi fitted to the recorded rotations
    x = np.cross([0.0, 1.0, 0.0] if abs(up[1]) < 0.9 else [1.0, 0.0, 0.0], up)
    x /= np.linalg.norm(x)
    g0 = np.stack([x, np.cross(up, x), up], axis=1)  # columns: ENU x, y, z in root-camera coordinates
    a = sum(recorded[n].T @ rel[n] @ g0 for n in known)
    psi = np.arctan2(a[0, 1] - a[1, 0], a[0, 0] + a[1, 1])
    c, s = np.cos(psi), np.sin(psi)
    return g0 @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_from_rotation_homography(h: np.ndarray, focal_px: float, width: int, height: int) -> float:
    """Heading change (degrees, clockwise seen from above) from image 1 to image 2 of a pure-rotation pair.

    ``h`` (3, 3) maps image-1 pixels to image-2 pixels; ``K⁻¹ h K`` ∝ cam2_from_cam1, whose rotation about
    the (level) camera's y axis is the heading change. NaN when the rotation is not close to a pure yaw.
    """
    k = np.array([[focal_px, 0, width / 2.0], [0, focal_px, height / 2.0], [0, 0, 1.0]])
    r, _ = nearest_rotation(np.linalg.inv(k) @ h @ k)
    yaw = np.degrees(np.arctan2(-r[0, 2], r[0, 0]))
    tilt = np.degrees(np.arccos(np.clip(r[1, 1], -1, 1)))  # rotation away from the y (vertical) axis
    return float(yaw) if tilt < 10 else float("nan")


def missing_headings(database: Path, manifest: pd.DataFrame) -> dict[str, float]:
    """Headings (degrees) of frames without one, from their pure-rotation pairs with frames of known heading.

    For each such frame: the circular median over its verified same-panorama pairs of (known heading + yaw
    change from the pair's homography, at the cameras' focal priors).
    """
    groups = pano_groups(manifest)
    known = {p: h for p, h in zip(manifest["path"], manifest["compass_deg"], strict=True) if np.isfinite(h)}
    unknown = {p for p in manifest["path"] if p not in known}
    if not unknown:
        return {}
    db = pycolmap.Database.open(database)
    votes: dict[str, list[float]] = {}
    try:
        images = {im.image_id: im for im in db.read_all_images()}
        pair_ids, geoms = db.read_two_view_geometries()
        for pid, geom in zip(pair_ids, geoms, strict=True):
            i1, i2 = pycolmap.pair_id_to_image_pair(pid)
            a, b = images[i1].name, images[i2].name
            if groups.get(a) != groups.get(b) or len(geom.inlier_matches) < 30 or ((a in unknown) == (b in unknown)):
                continue
            cam = db.read_camera(images[i1].camera_id)
            yaw = yaw_from_rotation_homography(
                np.asarray(geom.H, float), float(cam.focal_length), cam.width, cam.height
            )
            if not np.isfinite(yaw):
                continue
            if a in unknown:
                votes.setdefault(a, []).append(known[b] - yaw)
            else:
                votes.setdefault(b, []).append(known[a] + yaw)
    finally:
        db.close()
    out = {}
    for path, v in votes.items():
        ang = np.radians(v)
        resultant = np.hypot(np.sin(ang).mean(), np.cos(ang).mean())
        if len(v) < 2 or resultant < 0.995:  # pairs disagree by more than ~6°: leave the frame out of the rig
            continue
        mean = np.arctan2(np.sin(ang).mean(), np.cos(ang).mean())
        out[path] = float(np.degrees(mean) % 360)
    for dup, primary in duplicate_primary(manifest).items():
        if dup in unknown and primary in out:
            out[dup] = out[primary]
    return out


def pair_homography(db: pycolmap.Database, image_a, image_b, matches: np.ndarray) -> tuple[np.ndarray | None, int]:
    """The homography (3, 3; image-a px -> image-b px) refitted on a pair's matches (K, 2) by RANSAC at 3 px,
    and its inlier count (None, 0 when there is none)."""
    ka = np.asarray(db.read_keypoints(image_a.image_id))[:, :2]
    kb = np.asarray(db.read_keypoints(image_b.image_id))[:, :2]
    h, mask = cv2.findHomography(ka[matches[:, 0]], kb[matches[:, 1]], cv2.RANSAC, 3.0)
    return (None, 0) if h is None else (h, int(mask.sum()))


def _intrinsics(camera: pycolmap.Camera) -> np.ndarray:
    """K (3, 3) at the camera's focal prior, principal point at the image centre."""
    f = camera.focal_length
    return np.array([[f, 0, camera.width / 2], [0, f, camera.height / 2], [0, 0, 1.0]])


def pair_rotation(db: pycolmap.Database, image_a, image_b, matches: np.ndarray, *, min_inliers: int):
    """``b_from_a`` (3, 3) of a pure-rotation pair and its homography inliers, or None.

    The homography is refitted on the pair's matches (``pair_homography``); the rotation is the one nearest to
    ``K_b⁻¹ H K_a`` at the cameras' focal priors. None with fewer than ``min_inliers`` inliers or when the
    singular values are more than 2 % apart (not a rotation at these focal lengths).
    """
    h, inliers = pair_homography(db, image_a, image_b, matches)
    if h is None or inliers < min_inliers:
        return None
    k_a, k_b = _intrinsics(db.read_camera(image_a.camera_id)), _intrinsics(db.read_camera(image_b.camera_id))
    b_from_a, spread = nearest_rotation(np.linalg.inv(k_b) @ h @ k_a)
    return None if spread > 1.02 else (b_from_a, inliers)


def sibling_rotations(database: Path, manifest: pd.DataFrame, *, min_inliers: int) -> dict[str, np.ndarray]:
    """cam_from_enu (3, 3) of frames without a numeric heading, from their best same-panorama sibling.

    For each such frame, the sibling with a recorded heading that it shares the most verified matches with: the
    homography refitted on those matches (RANSAC, 3 px; at least ``min_inliers`` inliers), at the two cameras'
    focal priors (principal points at the centres), gives ``sibling_from_frame`` = the rotation nearest to
    ``K⁻¹ H K``; the frame's rotation is that applied to the sibling's (level, at its heading). A pair whose
    homography is not close to a rotation (singular values more than 2 % apart) is left out.
    """
    groups = pano_groups(manifest)
    known = {p: h for p, h in zip(manifest["path"], manifest["compass_deg"], strict=True) if np.isfinite(h)}
    out: dict[str, np.ndarray] = {}
    db = pycolmap.Database.open(database)
    try:
        images = {im.name: im for im in db.read_all_images()}
        for path in sorted(p for p in manifest["path"] if p not in known and p in images and p in groups):
            a = images[path]
            best = None
            for sib in (p for p in known if groups.get(p) == groups[path] and p in images):
                b = images[sib]
                if not db.exists_two_view_geometry(a.image_id, b.image_id):
                    continue
                m = np.asarray(db.read_two_view_geometry(a.image_id, b.image_id).inlier_matches)
                if len(m) >= min_inliers and (best is None or len(m) > len(best[1])):
                    best = (sib, m)
            if best is None:
                continue
            sib, m = best
            found = pair_rotation(db, a, images[sib], m, min_inliers=min_inliers)
            if found is not None:
                out[path] = found[0].T @ cam_from_enu_heading(known[sib])  # found[0]: sibling_from_frame
    finally:
        db.close()
    return out


def homography_rotations(
    database: Path, manifest: pd.DataFrame, *, min_inliers: int
) -> tuple[dict[str, np.ndarray], dict]:
    """cam_from_enu (3, 3) of panorama frames from the homographies between siblings (``rigs.panorama_rotations``).

    Every same-panorama pair with at least ``min_inliers`` verified matches gets its homography refitted (RANSAC,
    3 px); the rotation nearest to ``K_b⁻¹ H K_a`` at the cameras' focal priors is the pair's relative rotation
    (left out when the singular values are more than 2 % apart). Per panorama these are averaged, the vertical is
    the axis the frames turn about, and the panorama's yaw is fitted to the recorded headings: a frame whose
    recorded heading is off, or that was cut at a pitch (montbenon-dev: 20° up, every frame), is placed where its
    images say. Returns (rotations, diagnostics).
    """
    groups = pano_groups(manifest)
    recorded = {
        p: cam_from_enu_heading(h) for p, h in zip(manifest["path"], manifest["compass_deg"], strict=True)
        if np.isfinite(h)
    }  # fmt: skip
    edges: dict[str, dict[tuple[str, str], tuple[np.ndarray, int]]] = {}
    db = pycolmap.Database.open(database)
    try:
        images = {im.image_id: im for im in db.read_all_images()}
        pair_ids, geoms = db.read_two_view_geometries()
        for pid, geom in zip(pair_ids, geoms, strict=True):
            i1, i2 = pycolmap.pair_id_to_image_pair(pid)
            a, b = images[i1], images[i2]
            group = groups.get(a.name)
            m = np.asarray(geom.inlier_matches)
            if group is None or groups.get(b.name) != group or len(m) < min_inliers:
                continue
            found = pair_rotation(db, a, b, m, min_inliers=min_inliers)
            if found is not None:
                edges.setdefault(group, {})[(a.name, b.name)] = found
    finally:
        db.close()
    out: dict[str, np.ndarray] = {}
    pairs = dropped = 0
    change: list[float] = []
    elevation: list[float] = []
    for group in sorted(edges):
        rot, diag = panorama_rotations(edges[group], {p: r for p, r in recorded.items() if groups.get(p) == group})
        out.update(rot)
        pairs += diag["pairs"]
        dropped += diag["pairs_dropped"]
        change += diag["change_from_recorded_deg"]
        elevation += diag["elevation_deg"]
    summary = {
        "frames": len(out),
        "sibling_pairs": pairs,
        "sibling_pairs_dropped": dropped,
        "frames_without_recorded_heading": sum(1 for p in out if p not in recorded),
        "change_from_recorded_heading_deg": (
            {"median": float(np.median(change)), "max": float(np.max(change))} if change else None
        ),
        "elevation_deg": (  # of the frames' optical axes above the horizon (cut level: 0)
            {"median": float(np.median(elevation)), "min": float(np.min(elevation)), "max": float(np.max(elevation))}
            if elevation
            else None
        ),
    }
    return out, summary
