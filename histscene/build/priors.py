"""Priors of the contemporary mapping written into the COLMAP database: focal lengths (the manifest's, or each
panorama's self-calibration from its pure-rotation homographies) and GPS positions (``priors.enabled``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap

from histscene.build.pano_rotations import focal_from_rotation
from histscene.build.rigs import duplicate_primary, pano_groups
from histscene.config import ReconstructConfig
from histscene.geometry import geodetic_to_enu


def set_focal_priors(database: Path, manifest: pd.DataFrame) -> int:
    """Give each camera the EXIF-like focal length (px) of its image where the manifest has one."""
    focal = dict(zip(manifest["path"], manifest["focal_px"], strict=True))
    n = 0
    db = pycolmap.Database.open(database)
    try:
        for image in db.read_all_images():
            f = focal.get(image.name)
            if f is None or not np.isfinite(f) or f <= 0:
                continue
            _set_focal_prior(db, image.camera_id, f)
            n += 1
    finally:
        db.close()
    return n


def _set_focal_prior(db: pycolmap.Database, camera_id: int, focal_px: float) -> None:
    """Set a camera's focal length (px) in the database and mark it as a prior for the mapper."""
    cam = db.read_camera(camera_id)
    params = np.array(cam.params)
    for i in cam.focal_length_idxs():
        params[i] = focal_px
    cam.params = params
    cam.has_prior_focal_length = True
    db.update_camera(cam)


def panorama_focal_priors(database: Path, manifest: pd.DataFrame) -> dict:
    """Self-calibrate each panorama's focal length from its pure-rotation pairs and set it as the prior.

    Uses the verified homographies of pairs whose two frames belong to one panorama group (rigs.py). A
    group without a usable pair takes the median over all groups. Returns diagnostics (px).
    """
    groups = pano_groups(manifest)
    dups = duplicate_primary(manifest)
    db = pycolmap.Database.open(database)
    try:
        images = {im.image_id: im for im in db.read_all_images()}
        per_group: dict[str, list[float]] = {}
        pair_ids, geoms = db.read_two_view_geometries()
        for pid, geom in zip(pair_ids, geoms, strict=True):
            i1, i2 = pycolmap.pair_id_to_image_pair(pid)
            a, b = images[i1].name, images[i2].name
            if a in dups or b in dups or groups.get(a) != groups.get(b) or len(geom.inlier_matches) < 30:
                continue
            h = np.asarray(geom.H, float)
            if not np.isfinite(h).all() or abs(np.linalg.det(h)) < 1e-12:
                continue
            cam = db.read_camera(images[i1].camera_id)
            f = focal_from_rotation(h, cam.width, cam.height)
            if np.isfinite(f):
                per_group.setdefault(groups[a], []).append(f)
        if not per_group:
            return {"groups_calibrated": 0}
        overall = float(np.median(np.concatenate([np.asarray(v) for v in per_group.values()])))
        n = 0
        for image in images.values():
            g = groups.get(image.name)
            if g is None:
                continue
            f = float(np.median(per_group[g])) if g in per_group else overall
            _set_focal_prior(db, image.camera_id, f)
            n += 1
    finally:
        db.close()
    return {"groups_calibrated": len(per_group), "images_with_prior": n, "median_focal_px": overall}


def write_position_priors(database: Path, manifest: pd.DataFrame, origin, cfg: ReconstructConfig) -> int:
    """GPS positions (ENU metres, height = origin + ``priors.height_m``) as the mapper's position priors."""
    rows = manifest.set_index("path")
    cov = np.diag([cfg.priors.sigma_m**2, cfg.priors.sigma_m**2, cfg.priors.sigma_up_m**2])
    n = 0
    db = pycolmap.Database.open(database)
    try:
        for image in db.read_all_images():
            if image.name not in rows.index:
                continue
            r = rows.loc[image.name]
            if not (np.isfinite(r["lat"]) and np.isfinite(r["lon"])):
                continue
            xyz = geodetic_to_enu(r["lat"], r["lon"], origin[2] + cfg.priors.height_m, origin)
            prior = pycolmap.PosePrior()
            prior.corr_data_id = image.data_id
            prior.position = np.asarray(xyz, float).reshape(3, 1)
            prior.position_covariance = cov
            prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
            db.write_pose_prior(prior)
            n += 1
    finally:
        db.close()
    return n
