"""A small exact rasteriser for the demo scene: planar textured quads, z-buffer, analytic depth.

Pixel convention (COLMAP / OpenCV intrinsics): pixel (col i, row j) covers [i, i+1) x [j, j+1); its centre
is at (i + 0.5, j + 0.5); a world point X projects to ``K (R X + t)`` dehomogenised, in those coordinates.
Depth is the camera-frame z (metres) of the surface seen through each pixel centre, computed analytically
from the face's plane (exact, no interpolation), ``inf`` where only sky is seen.
"""

from __future__ import annotations

import cv2
import numpy as np

from histscene.demo.scene import DemoScene, Face
from histscene.demo.textures import make_texture
from histscene.geometry import Pose

NEAR_M = 0.1  # near clipping distance, metres
MAX_LEVELS = 6  # texture pyramid levels (1/32 resolution at the coarsest)


def _shade(scene: DemoScene, face: Face) -> float:
    """Lambert sun + sky ambient; vertical faces facing away from the sun keep ~60 % brightness."""
    ndl = max(0.0, float(face.normal @ scene.sun_direction))
    sky = 0.5 + 0.1 * float(face.normal[2])
    return min(1.05, sky + 0.55 * ndl)


def _pyramid(scene: DemoScene, fi: int, texture_scale: float) -> list[np.ndarray]:
    key = ("tex", fi, texture_scale)
    pyr = scene._cache.get(key)
    if pyr is None:
        f = scene.faces[fi]
        tex = make_texture(
            f.material, f.seed, float(np.linalg.norm(f.u)), float(np.linalg.norm(f.v)), f.params, scale=texture_scale
        )
        tex = np.clip(tex * _shade(scene, f) * 255.0, 0, 255).astype(np.uint8)
        pyr = [tex]
        while len(pyr) < MAX_LEVELS and min(pyr[-1].shape[:2]) >= 8:
            pyr.append(cv2.pyrDown(pyr[-1]))
        scene._cache[key] = pyr
    return pyr


def _sky(pose: Pose, k_inv: np.ndarray, width: int, height: int) -> np.ndarray:
    """Sky gradient by ray elevation: pale at the horizon, deeper blue at the zenith. (H, W, 3) uint8."""
    step = 8
    us = np.arange(0, width + step, step, dtype=np.float64)
    vs = np.arange(0, height + step, step, dtype=np.float64)
    uu, vv = np.meshgrid(us, vs)
    rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ k_inv.T @ pose.rotation  # world directions
    elev = rays[..., 2] / np.linalg.norm(rays, axis=-1)
    t = np.clip(elev, 0, 1)[..., None] ** 0.6
    horizon, zenith = np.array([225.0, 228.0, 232.0]), np.array([95.0, 135.0, 200.0])
    small = (horizon * (1 - t) + zenith * t).astype(np.float32)
    return cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR).astype(np.uint8)


def _clip_near(pts_cam: np.ndarray) -> np.ndarray:
    """Sutherland–Hodgman clip of a convex polygon (N, 3) in camera space against z >= NEAR_M."""
    out = []
    n = len(pts_cam)
    for i in range(n):
        a, b = pts_cam[i], pts_cam[(i + 1) % n]
        ina, inb = a[2] >= NEAR_M, b[2] >= NEAR_M
        if ina:
            out.append(a)
        if ina != inb:
            s = (NEAR_M - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out).reshape(-1, 3)


def render_view(
    scene: DemoScene,
    pose: Pose,
    K: np.ndarray,
    width: int,
    height: int,
    *,
    epoch: str = "contemporary",
    with_rgb: bool = True,
    texture_scale: float = 1.0,
) -> dict[str, np.ndarray]:
    """Render the demo scene from ``pose`` (cam_from_world, OpenCV axes, ENU metres) with intrinsics ``K``.

    Args:
        K: (3, 3) pinhole intrinsics of the output image (pixel centres at +0.5, as in COLMAP).
        width, height: output size in pixels.
        epoch: ``contemporary`` or ``historic``: which epoch's objects exist.
        with_rgb: False skips texturing (depth and landmark mask only: fast).
        texture_scale: multiplies every material's texture density (px per metre).

    Returns:
        ``rgb`` uint8 (H, W, 3) (zeros when ``with_rgb`` is False), ``depth`` float32 (H, W) camera-frame z in
        metres (``inf`` for sky), ``landmark_mask`` bool (H, W) (pixels on the monument), ``face_id`` int32
        (H, W) (index into ``scene.faces``, -1 for sky).
    """
    K = np.asarray(K, float)
    k_inv = np.linalg.inv(K)
    rot, t = pose.rotation, pose.translation
    centre = pose.centre
    idx = scene.face_indices(epoch)
    key = ("corners", epoch)
    if key not in scene._cache:
        fs = [scene.faces[i] for i in idx]
        corners = np.stack([np.stack([f.origin, f.origin + f.u, f.origin + f.u + f.v, f.origin + f.v]) for f in fs])
        normals = np.stack([f.normal for f in fs])
        origins = np.stack([f.origin for f in fs])
        scene._cache[key] = (corners, normals, origins)
    corners, normals, origins = scene._cache[key]

    # cull: back faces, faces behind the near plane, faces entirely outside one frustum side
    front = ((centre[None] - origins) * normals).sum(1) > 1e-9
    cam = corners @ rot.T + t  # (F, 4, 3)
    p = cam @ K.T
    outside = (
        np.all(cam[..., 2] < NEAR_M, 1)
        | np.all(p[..., 0] < 0, 1)
        | np.all(p[..., 1] < 0, 1)
        | np.all(p[..., 0] > width * p[..., 2], 1)
        | np.all(p[..., 1] > height * p[..., 2], 1)
    )
    keep = np.flatnonzero(front & ~outside)
    # front-to-back, so that the occlusion test below can skip hidden faces
    zmin = cam[keep, :, 2].min(1)
    order = np.argsort(zmin, kind="stable")
    keep, zmin = keep[order], zmin[order]

    # per-face quantities, vectorised: camera-frame plane n_c . X = d, homography (a, b, 1) -> image
    fidx = idx[keep]
    n_c = normals[keep] @ rot.T
    o_c = cam[keep, 0]
    d_all = (n_c * o_c).sum(1)
    coef_all = (n_c @ k_inv).astype(np.float32)  # n_c . K^-1 (u, v, 1)
    u_c = (corners[keep, 1] - corners[keep, 0]) @ rot.T
    v_c = (corners[keep, 3] - corners[keep, 0]) @ rot.T
    h_all = K[None] @ np.stack([u_c, v_c, o_c], axis=2)
    with np.errstate(all="ignore"):
        hinv_all = np.linalg.inv(h_all)
        dets = np.abs(np.linalg.det(hinv_all))
    pix = p[keep, :, :2] / np.maximum(p[keep, :, 2:3], 1e-9)
    all_front = np.all(cam[keep, :, 2] >= NEAR_M, 1)

    zbuf = np.full((height, width), np.inf, np.float32)
    fid = np.full((height, width), -1, np.int32)
    rgb = _sky(pose, k_inv, width, height) if with_rgb else np.zeros((height, width, 3), np.uint8)
    zflat, fflat, rflat = zbuf.reshape(-1), fid.reshape(-1), rgb.reshape(-1, 3)  # views, not copies
    for j in range(len(keep)):
        fi = int(fidx[j])
        if all_front[j]:
            pp = pix[j]
        else:
            poly = _clip_near(cam[keep[j]])
            if len(poly) < 3:
                continue
            pp = poly @ K.T
            pp = pp[:, :2] / pp[:, 2:3]
        x0 = min(max(int(np.floor(pp[:, 0].min() - 0.5)), 0), width)
        x1 = min(max(int(np.ceil(pp[:, 0].max() + 0.5)), 0), width)
        y0 = min(max(int(np.floor(pp[:, 1].min() - 0.5)), 0), height)
        y1 = min(max(int(np.ceil(pp[:, 1].max() + 0.5)), 0), height)
        if x1 <= x0 or y1 <= y0:
            continue
        if zbuf[y0:y1, x0:x1].max() < zmin[j]:  # everything in its bounding box is already nearer: hidden
            continue
        # candidate pixels: the projected polygon, filled and outlined (a superset); the exact test follows
        cand = np.zeros((y1 - y0, x1 - x0), np.uint8)
        pts = np.round((pp - 0.5 - np.array([x0, y0])) * 16).astype(np.int32)  # 4 fractional bits
        cv2.fillConvexPoly(cand, pts, 1, cv2.LINE_8, 4)
        cv2.polylines(cand, [pts], True, 1, 1, cv2.LINE_8, 4)
        ys, xs = np.nonzero(cand)
        if len(ys) == 0:
            continue
        flat = (ys + y0) * width + (xs + x0)  # indices into the raveled frame buffers
        us = xs.astype(np.float32) + np.float32(x0 + 0.5)
        vs = ys.astype(np.float32) + np.float32(y0 + 0.5)
        # a pixel ray r = K^-1 (u, v, 1) meets the plane at z = d / (n_c . r): depth test first (cheap)
        coef = coef_all[j]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.float32(d_all[j]) / (coef[0] * us + coef[1] * vs + coef[2])
        ok = (z > NEAR_M) & (z < zflat[flat])
        if not ok.any():
            continue
        flat, us, vs, z = flat[ok], us[ok], vs[ok], z[ok]
        # texture coordinates (a, b) in [0, 1]^2 of the ray-plane hit (X = o + a u + b v) via H^-1
        hf = hinv_all[j].astype(np.float32)
        wq = hf[2, 0] * us + hf[2, 1] * vs + hf[2, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            a = (hf[0, 0] * us + hf[0, 1] * vs + hf[0, 2]) / wq
            b = (hf[1, 0] * us + hf[1, 1] * vs + hf[1, 2]) / wq
        ok = (a >= 0) & (a < 1) & (b >= 0) & (b < 1)
        if not ok.all():
            if not ok.any():
                continue
            flat, z, a, b, wq = flat[ok], z[ok], a[ok], b[ok], wq[ok]
        zflat[flat] = z
        fflat[flat] = fi
        if not with_rgb:
            continue
        pyr = _pyramid(scene, fi, texture_scale)
        th, tw = pyr[0].shape[:2]
        # mip level from the texel footprint: |det J| of (u, v) -> texel coordinates, at the median pixel
        wmed = abs(float(wq[len(wq) // 2]))  # a pixel in the middle of the visible part
        det = dets[j] * tw * th / max(wmed, 1e-30) ** 3
        level = int(np.clip(np.floor(0.5 * np.log2(max(det, 1e-12)) + 0.3), 0, len(pyr) - 1))
        tex = pyr[level]
        lh, lw = tex.shape[:2]
        n = len(a)
        cols = 1024  # remap wants maps under 32767 rows: lay the pixel list out as a 2-D block
        rows = -(-n // cols)
        mx = np.full(rows * cols, -1.0, np.float32)
        my = np.full(rows * cols, -1.0, np.float32)
        mx[:n] = a * np.float32(lw) - np.float32(0.5)
        my[:n] = b * np.float32(lh) - np.float32(0.5)
        sample = cv2.remap(
            tex, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        rflat[flat] = sample.reshape(-1, 3)[:n]
    if "landmark_faces" not in scene._cache:
        scene._cache["landmark_faces"] = np.array([f.landmark for f in scene.faces] + [False])
    landmark_faces = scene._cache["landmark_faces"]
    return {
        "rgb": rgb,
        "depth": zbuf,
        "landmark_mask": landmark_faces[fid],  # fid -1 picks the trailing False
        "face_id": fid,
    }
