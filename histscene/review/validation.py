"""validate-poses: render each registered historic pose (and a seeded sample of contemporary ones), compare,
reproject the sparse points, write diagnostics (``layout.validation``), overlays, pre-screen proposals and the
review page.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from tqdm import tqdm

from histscene.config import ValidateConfig
from histscene.errors import HistsceneError
from histscene.geometry import Pose
from histscene.io import load_model, read_rgb, sha256_file
from histscene.layout import SceneLayout, atomic_path, write_parquet
from histscene.review import decisions as dec
from histscene.review.diagnostics import (
    DiagnosticsConfig,
    canny_edges,
    image_diagnostics,
    project,
    reprojection_stats,
    to_grey,
)
from histscene.review.prescreen import prescreen

log = logging.getLogger(__name__)


@dataclass(kw_only=True)
class Query:
    """One image to check: its pose (cam_from_world, ENU) and full-resolution pycolmap camera."""

    image_id: str
    role: str  # historic | contemporary
    path: Path | None
    pose: Pose
    camera: object  # pycolmap.Camera
    observed_xy: np.ndarray | None = None  # (M, 2) px keypoints with a 3D point
    observed_xyz: np.ndarray | None = None  # (M, 3) ENU m, the 3D points they observe
    reproj_source: str = "none"  # sfm_track | registration_inliers | none
    provenance: dict = field(default_factory=dict)  # registration fields shown on the review page

    def pose_digest(self) -> str:
        cam = self.camera
        blob = json.dumps(
            [np.round(self.pose.matrix(), 9).tolist(), cam.model.name, cam.width, cam.height, list(cam.params)]
        )
        return hashlib.sha256(blob.encode()).hexdigest()[:12]


# --------------------------------------------------------------------------- loading the queries


def _camera(model: str, width: int, height: int, params):
    import pycolmap

    cam = pycolmap.Camera(model=model, width=int(width), height=int(height), params=[float(p) for p in params])
    if not cam.verify_params():
        raise HistsceneError(f"params {list(params)} do not fit camera_model {model} ({cam.params_info})")
    return cam


def _manifest_paths(layout: SceneLayout, role: str) -> dict[str, Path]:
    path = layout.manifest(role)
    if not path.exists():
        return {}
    m = pd.read_parquet(path, columns=["image_id", "path"])
    return {str(r.image_id): layout.abs(r.path) for r in m.itertuples() if isinstance(r.path, str)}


def _track(rec, image) -> tuple[np.ndarray, np.ndarray]:
    xy, xyz = [], []
    for p2 in image.points2D:
        if p2.has_point3D():
            xy.append(p2.xy)
            xyz.append(rec.points3D[p2.point3D_id].xyz)
    return np.array(xy, float).reshape(-1, 2), np.array(xyz, float).reshape(-1, 3)


def load_queries(layout: SceneLayout, rec, config: ValidateConfig) -> tuple[list[Query], list[dict]]:
    """Historic queries from the registration table and a seeded contemporary sample from the model.

    Returns the queries and rows for registered images that cannot be checked (e.g. their file is gone).
    """
    if not layout.registration.exists():
        raise FileNotFoundError(f"{layout.registration}: no registration table (run the register stage first)")
    reg = pd.read_parquet(layout.registration)
    missing_cols = {"image_id", "status", "qw", "qx", "qy", "qz", "tx", "ty", "tz", "camera_model", "width",
                    "height", "params"} - set(reg.columns)  # fmt: skip
    if missing_cols:
        raise HistsceneError(f"{layout.registration}: missing column(s) {sorted(missing_cols)}")
    by_stem = {Path(img.name).stem: img for img in rec.images.values() if img.has_pose}
    hist_paths = _manifest_paths(layout, "historic")
    queries, problems = [], []
    for row in reg[reg["status"] == "registered"].itertuples(index=False):
        image_id = str(row.image_id)
        where = f"{layout.registration}: entry {image_id!r}"
        try:
            params = json.loads(row.params) if isinstance(row.params, str) else list(row.params)
            pose = Pose.from_qt([row.qw, row.qx, row.qy, row.qz], [row.tx, row.ty, row.tz])
            if not np.isfinite(pose.matrix()).all():
                raise HistsceneError("pose columns qw..tz are not finite")
            camera = _camera(row.camera_model, row.width, row.height, params)
        except (ValueError, TypeError, RuntimeError) as err:  # pycolmap raises on a wrong parameter count
            problems.append(
                {"image_id": image_id, "role": "historic", "status": "bad_entry", "message": f"{where}: {err}"}
            )
            continue
        # The register stage solves against layout.enu_model_dir, whose frame is ENU for a metric scene and the
        # model's own frame (copied unchanged) otherwise (`frame` column): either way the pose and the points
        # share one frame, so no transform is applied here.
        path = hist_paths.get(image_id)
        prov = {
            k: _plain(getattr(row, k))
            for k in (
                "frame",
                "num_inliers",
                "inlier_ratio",
                "reproj_rmse_px",
                "intrinsics_origin",
                "focal_px",
                "provenance",
            )  # fmt: skip
            if hasattr(row, k)
        }
        q = Query(image_id=image_id, role="historic", path=path, pose=pose, camera=camera, provenance=prov)
        if image_id in by_stem:
            q.observed_xy, q.observed_xyz = _track(rec, by_stem[image_id])
            q.reproj_source = "sfm_track"
        else:
            work = layout.registration_work / f"{image_id}.npz"
            if work.exists():
                with np.load(work) as z:
                    if {"points2D", "points3D"} <= set(z.files):
                        q.observed_xy, q.observed_xyz = z["points2D"], z["points3D"]
                        q.reproj_source = "registration_inliers"
        if path is None or not path.exists():
            problems.append({
                "image_id": image_id, "role": "historic", "status": "missing_image",
                "message": f"{where}: image file {path or '(no manifest path)'} is missing",
            })  # fmt: skip
            continue
        queries.append(q)

    modern_paths = _manifest_paths(layout, "contemporary")
    candidates = sorted(s for s in by_stem if s in modern_paths and modern_paths[s].exists())
    rng = np.random.default_rng(config.seed)
    take = sorted(rng.choice(len(candidates), min(config.modern_sample, len(candidates)), replace=False).tolist())
    for i in take:
        image_id = candidates[i]
        img = by_stem[image_id]
        cfw = img.cam_from_world()
        pose = Pose(np.asarray(cfw.rotation.matrix()), np.asarray(cfw.translation))
        cam = rec.cameras[img.camera_id]
        camera = _camera(cam.model.name, cam.width, cam.height, cam.params)
        xy, xyz = _track(rec, img)
        queries.append(
            Query(
                image_id=image_id,
                role="contemporary",
                path=modern_paths[image_id],
                pose=pose,
                camera=camera,
                observed_xy=xy,
                observed_xyz=xyz,
                reproj_source="sfm_track",
                provenance={"source": "SfM model pose"},
            )  # fmt: skip
        )
    return queries, problems


def _plain(v):
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and np.isnan(v):
        return None
    return v


# --------------------------------------------------------------------------- one image


def work_camera(camera, long_side: int):
    """A copy of a pycolmap camera rescaled so its long side is at most ``long_side`` px."""
    import copy

    cam = copy.copy(camera)
    scale = min(1.0, long_side / max(camera.width, camera.height))
    if scale < 1.0:
        cam.rescale(max(1, round(camera.width * scale)), max(1, round(camera.height * scale)))
    return cam


def undistort_to_pinhole(image: np.ndarray, cam) -> tuple[np.ndarray, np.ndarray]:
    """Resample ``image`` (already at ``cam``'s size) to the pinhole camera with ``cam``'s focal lengths and
    principal point (distortion removed). Returns the image and that pinhole K (3, 3), COLMAP pixel convention.
    """
    K = np.asarray(cam.calibration_matrix(), float)
    if cam.model.name in ("SIMPLE_PINHOLE", "PINHOLE"):
        return image, K
    h, w = cam.height, cam.width
    jj, ii = np.mgrid[0:h, 0:w]
    rays = np.stack([(ii + 0.5 - K[0, 2]) / K[0, 0], (jj + 0.5 - K[1, 2]) / K[1, 1], np.ones((h, w))], -1)
    src = np.asarray(cam.img_from_cam(rays.reshape(-1, 3)), float).reshape(h, w, 2) - 0.5
    out = cv2.remap(image, src[..., 0].astype(np.float32), src[..., 1].astype(np.float32), cv2.INTER_LINEAR)
    return out, K


def check_image(q: Query, image_rgb: np.ndarray, renderer, rec_xyz: np.ndarray, config: ValidateConfig) -> dict:
    """Diagnostics of one query: render at its pose, compare, reproject. Returns a row plus ``_arrays``."""
    cam = q.camera
    if image_rgb.shape[:2] != (cam.height, cam.width):
        # the registration stored the size of the file; a different file means the entry is stale
        raise HistsceneError(
            f"image {q.image_id}: file is {image_rgb.shape[1]}x{image_rgb.shape[0]} px but the registration "
            f"says {cam.width}x{cam.height} px"
        )
    repro = reprojection_stats(cam, q.pose, rec_xyz, q.observed_xy, q.observed_xyz)
    wcam = work_camera(cam, config.diagnostics.work_long_side)
    small = cv2.resize(image_rgb, (wcam.width, wcam.height), interpolation=cv2.INTER_AREA)
    query_pin, K = undistort_to_pinhole(small, wcam)
    render = renderer.render(q.pose, K, wcam.width, wcam.height)
    qg, rg = to_grey(query_pin), to_grey(render["rgb"])
    row = {"status": "ok", "message": ""}
    if repro["num_points_in_view"] == 0:
        row = {"status": "no_points_in_view", "message": "no sparse point projects into the image at this pose"}
    dcfg = config.diagnostics
    if renderer.name != "sparse":  # the render smoothing only hides splat boundaries
        dcfg = replace(dcfg, render_smooth_sigma_px=0.0)
    diag = image_diagnostics(qg, rg, render["opacity"], dcfg)
    row |= diag | repro | {"work_width": wcam.width, "work_height": wcam.height}
    if dcfg.render_smooth_sigma_px > 0:  # the overlay shows the edges that were scored
        rg = cv2.GaussianBlur(rg, (0, 0), dcfg.render_smooth_sigma_px)
    row["_arrays"] = {"query_pin": query_pin, "render": render, "qg": qg, "rg": rg}
    return row


# --------------------------------------------------------------------------- overlays


def _write_png(path: Path, rgb: np.ndarray) -> None:
    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise OSError(f"{path}: could not write PNG")


def points_overlay(
    q: Query, image_rgb: np.ndarray, rec_xyz: np.ndarray, long_side: int, max_points: int = 3000
) -> np.ndarray:
    """The query with the sparse points reprojected at its pose (cyan pixels, at most ``max_points`` of them)
    and, where the image has a track,
    each observed keypoint (yellow circle) joined to its point's projection (red line = reprojection error)."""
    cam = q.camera
    s = min(1.0, long_side / max(cam.width, cam.height))
    out = cv2.resize(image_rgb, (round(cam.width * s), round(cam.height * s)), interpolation=cv2.INTER_AREA)
    out = (out.astype(np.float32) * 0.75).astype(np.uint8)  # dim so the points stand out
    uv, ok = project(cam, q.pose, rec_xyz)
    uv = uv[ok]
    if len(uv) > max_points:  # a seeded subset: every point drawn would hide the photograph
        uv = uv[np.random.default_rng(0).choice(len(uv), max_points, replace=False)]
    px = np.clip((uv * s).astype(int), 0, [out.shape[1] - 1, out.shape[0] - 1])
    out[px[:, 1], px[:, 0]] = (0, 255, 255)
    if q.observed_xy is not None and len(q.observed_xy):
        uvo, oko = project(cam, q.pose, q.observed_xyz)
        for (x0, y0), (x1, y1) in zip(q.observed_xy[oko] * s, uvo[oko] * s, strict=True):
            cv2.circle(out, (int(x0), int(y0)), 3, (255, 255, 0), 1)
            cv2.line(out, (int(x0), int(y0)), (int(x1), int(y1)), (255, 0, 0), 1)
    return out


def compare_overlay(arrays: dict, config: DiagnosticsConfig) -> np.ndarray:
    """query | render | edges side by side: query edges red, render edges green, both yellow, on grey."""
    q8 = (np.clip(arrays["query_pin"], 0, 255)).astype(np.uint8)
    r8 = (arrays["render"]["rgb"] * 255).astype(np.uint8)
    qe = canny_edges(arrays["qg"], config)
    re = canny_edges(arrays["rg"], config)
    base = (arrays["qg"] * 110).astype(np.uint8)
    edges = np.stack([base, base, base], -1)
    edges[qe] = (255, 40, 40)
    edges[re] = (40, 255, 40)
    edges[qe & re] = (255, 255, 0)
    sep = np.full((q8.shape[0], 4, 3), 255, np.uint8)
    return np.concatenate([q8, sep, r8, sep, edges], axis=1)


# --------------------------------------------------------------------------- the stage


def validate_poses(layout: SceneLayout, *, config: ValidateConfig | None = None, overwrite: bool = False) -> dict:
    """Check every registered historic pose of a scene (plus a contemporary sample); see the module docstring.

    Rows whose image, pose, renderer and config are unchanged are kept from the previous run unless
    ``overwrite``. Returns a JSON-able summary.
    """

    from histscene.render import select_renderer

    config = config or ValidateConfig()
    t0 = time.perf_counter()
    layout.require()
    rec = load_model(layout, frame="enu")
    rec_xyz = np.array([p.xyz for p in rec.points3D.values()], float).reshape(-1, 3)
    queries, problems = load_queries(layout, rec, config)
    renderer = select_renderer(layout, config.renderer)
    log.info("validate-poses %s: %d images, renderer %s", layout.name, len(queries), renderer.name)
    digest = config.digest()

    previous = {}
    if layout.validation.exists() and not overwrite:
        old = pd.read_parquet(layout.validation)
        previous = {r["image_id"]: r for r in old.to_dict("records")}
    rows, reused = [], 0
    for q in tqdm(queries, desc=f"validate-poses {layout.name}", unit="image", disable=None):
        # the image's bytes are part of the key: a replaced file is checked again
        content = sha256_file(q.path)[:12] if q.path is not None and Path(q.path).is_file() else "none"
        key = f"{q.pose_digest()}-{renderer.name}-{digest}-{content}"
        old = previous.get(q.image_id)
        names = {
            "overlay_points": layout.rel(layout.overlays_dir / f"{q.image_id}_points.png"),
            "overlay_compare": layout.rel(layout.overlays_dir / f"{q.image_id}_compare.png"),
        }
        if old is not None and old.get("key") == key and all(layout.abs(p).exists() for p in names.values()):
            rows.append(old)
            reused += 1
            continue
        base = {"image_id": q.image_id, "role": q.role, "renderer": renderer.name, "key": key,
                "reproj_source": q.reproj_source, "provenance": json.dumps(q.provenance, default=str)}  # fmt: skip
        try:
            image = read_rgb(q.path)
            row = check_image(q, image, renderer, rec_xyz, config)
        except (FileNotFoundError, ValueError) as err:
            log.warning("validate-poses %s: %s: %s", layout.name, q.image_id, err)
            rows.append(base | {"status": "unreadable" if Path(q.path).exists() else "missing_image",
                                "message": str(err)})  # fmt: skip
            continue
        arrays = row.pop("_arrays")
        _write_png(layout.abs(names["overlay_points"]), points_overlay(q, image, rec_xyz, config.overlay_long_side))
        _write_png(layout.abs(names["overlay_compare"]), compare_overlay(arrays, config.diagnostics))
        rows.append(base | row | names)
    for p in problems:
        rows.append(p | {"renderer": renderer.name, "key": "", "reproj_source": "none", "provenance": "{}"})
        log.warning("%s", p["message"])

    table = pd.DataFrame(rows)
    decisions_out = [prescreen(r, config.prescreen) for r in table.to_dict("records")]
    table["prescreen"] = [d for d, _ in decisions_out]
    table["prescreen_reason"] = [why for _, why in decisions_out]
    table = table.sort_values(["role", "image_id"], kind="stable").reset_index(drop=True)
    write_parquet(layout.validation, table)

    summary = {
        "renderer": renderer.name,
        "images": int(len(table)),
        "historic": int((table["role"] == "historic").sum()),
        "contemporary": int((table["role"] == "contemporary").sum()),
        "reused": reused,
        "not_checkable": {str(r["image_id"]): r["status"] for r in rows if r.get("status") != "ok"},
        "prescreen_accept": int(((table["role"] == "historic") & (table["prescreen"] == "accept")).sum()),
        "config": asdict(config),
    }
    hist = table[table["role"] == "historic"]
    proposals = {str(r.image_id): (r.prescreen, r.prescreen_reason) for r in hist.itertuples()}
    try:
        if proposals or layout.decisions.exists():  # no file when there is nothing to decide (split: None)
            dec.save(layout, dec.apply_prescreen(dec.load(layout), proposals))
            summary["decisions"] = dec.summary(layout)
    except ValueError as err:
        log.error("%s; the pre-screen proposals were not saved and the file was left as it is", err)
        summary["decisions_error"] = str(err)
    from histscene.review.page import write_review_page

    write_review_page(layout)
    summary["seconds"] = round(time.perf_counter() - t0, 2)
    return summary
