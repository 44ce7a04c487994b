"""Stage *reconstruct*: SIFT structure-from-motion of the contemporary images with pycolmap.

SIFT extraction -> pair selection -> matching with geometric verification -> incremental mapping; the largest
model is written to ``sfm/model`` (COLMAP binary, the model's own arbitrary frame). Pair selection: exhaustive
matching costs O(n²) and is already minutes on two cores for ~200 images with 2 k features, so ``auto`` matches
exhaustively only up to ``exhaustive_max_images``; frames cut from panoramas (several images per pano id or per
identical GPS position) get stitch-aware ``pano`` pairs (``histscene/build/rigs.py``); other images are paired
with their GPS neighbours (plus sequential neighbours for images without GPS).

Options measured in docs/REGISTRATION.md: ``focal_from_panoramas`` (each frame's focal length from the
pure-rotation homographies inside its panorama, set as a prior) and ``pose_priors`` (GPS positions as
position priors of the incremental mapper: ``use_prior_position``).
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing
import os
import shutil
import sqlite3
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap

from histscene.build.ingest import read_manifest
from histscene.build.known_poses import can_use_known_poses, reconstruct_known_poses
from histscene.build.rigs import (
    cam_from_enu_heading,
    duplicate_primary,
    focal_from_rotation,
    nearest_rotation,
    pano_groups,
    pano_pairs,
    panorama_rotations,
    write_pano_rigs,
    yaw_from_rotation_homography,
)
from histscene.config import ReconstructConfig, SceneConfig
from histscene.errors import HistsceneError
from histscene.geometry import geodetic_to_enu
from histscene.layout import SceneLayout, atomic_path, write_json

log = logging.getLogger("histscene.reconstruct")


class ReconstructionError(HistsceneError):
    """SfM produced no usable model; the message says what was tried."""


def extraction_options(
    *, max_image_size: int, max_num_features: int, num_threads: int = -1, **sift
) -> pycolmap.FeatureExtractionOptions:
    """COLMAP SIFT extraction options. With several threads COLMAP numbers the images in the order their
    features are finished: ``number_images_in_order`` afterwards."""
    opts = pycolmap.FeatureExtractionOptions()
    opts.max_image_size = max_image_size
    opts.sift.max_num_features = max_num_features
    opts.num_threads = num_threads
    for k, v in sift.items():
        setattr(opts.sift, k, v)
    return opts


def spatial_pairs(names: list[str], enu: np.ndarray, *, neighbours: int, max_distance_m: float) -> set[tuple[str, str]]:
    """Each image with its ``neighbours`` nearest GPS neighbours within ``max_distance_m`` (ENU metres).

    Rows of ``enu`` that are NaN (no GPS) are paired with every other image.
    """
    pairs: set[tuple[str, str]] = set()
    have = ~np.isnan(enu).any(axis=1)
    idx = np.flatnonzero(have)
    if len(idx):
        xy = enu[idx, :2]
        d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
        for a in range(len(idx)):
            order = np.argsort(d[a], kind="stable")
            for b in order[1 : neighbours + 1]:
                if d[a, b] <= max_distance_m:
                    pairs.add(tuple(sorted((names[idx[a]], names[idx[b]]))))
    for i in np.flatnonzero(~have):
        for j in range(len(names)):
            if j != i:
                pairs.add(tuple(sorted((names[i], names[j]))))
    return pairs


def sequential_pairs(names: list[str], overlap: int) -> set[tuple[str, str]]:
    order = sorted(names)
    return {
        tuple(sorted((order[i], order[j])))
        for i in range(len(order))
        for j in range(i + 1, min(len(order), i + 1 + overlap))
    }


def exhaustive_pairs(names: list[str]) -> set[tuple[str, str]]:
    return {(a, b) for i, a in enumerate(sorted(names)) for b in sorted(names)[i + 1 :]}


def choose_pairs(manifest: pd.DataFrame, names: list[str], cfg: ReconstructConfig, origin) -> tuple[str, set]:
    """(method used, set of image-name pairs)."""
    method = cfg.pairing
    has_gps = manifest["lat"].notna() & manifest["lon"].notna()
    groups = pano_groups(manifest)
    panoramic = len(set(groups.values())) < 0.75 * len(groups)  # several frames per pano / GPS position
    if method == "auto":
        if len(names) <= cfg.exhaustive_max_images:
            method = "exhaustive"
        elif has_gps.mean() >= 0.5:
            method = "pano" if panoramic else "spatial"
        else:
            method = "sequential"
    enu = np.full((len(names), 3), np.nan)
    ok = has_gps.to_numpy()
    enu[ok] = geodetic_to_enu(manifest["lat"][ok], manifest["lon"][ok], np.zeros(ok.sum()) + origin[2], origin)
    if method not in PAIRINGS:
        raise ValueError(f"build.reconstruct.pairing {cfg.pairing!r} must be auto or one of {sorted(PAIRINGS)}")
    return method, PAIRINGS[method](manifest, names, enu, groups, cfg)


def _pano(manifest, names, enu, groups, cfg) -> set:
    centres: dict[str, list] = {}
    for name, xyz in zip(names, enu, strict=True):
        centres.setdefault(groups[name], []).append(xyz)
    mean = {g: np.mean(v, axis=0) for g, v in centres.items()}
    return pano_pairs(
        groups,
        mean,
        duplicate_primary(manifest),
        neighbours=cfg.pano_neighbours,
        max_distance_m=cfg.spatial_max_distance_m,
    )


PAIRINGS = {
    "exhaustive": lambda manifest, names, enu, groups, cfg: exhaustive_pairs(names),
    "spatial": lambda manifest, names, enu, groups, cfg: spatial_pairs(
        names, enu, neighbours=cfg.spatial_neighbours, max_distance_m=cfg.spatial_max_distance_m
    ),
    "sequential": lambda manifest, names, enu, groups, cfg: sequential_pairs(names, cfg.spatial_neighbours),
    "pano": _pano,
}


def number_images_in_order(database: Path, names: list[str]) -> bool:
    """Renumber a freshly extracted database so that image ``i`` of ``names`` has image, camera, rig and frame
    id ``i + 1``; returns whether anything changed.

    COLMAP's multi-threaded extractor numbers the images in the order their features are finished, which
    differs between runs; the mapper then visits them in another order and the model differs too.
    The database must hold features only (no matches yet), one camera per image and a trivial rig and frame
    per image, as ``pycolmap.extract_features`` leaves it with ``CameraMode.PER_IMAGE``.
    """
    db = pycolmap.Database.open(database)
    try:
        images = {im.name: im for im in db.read_all_images()}
        cameras = {cam.camera_id: cam for cam in db.read_all_cameras()}
        missing = [n for n in names if n not in images]
        if missing or len(images) != len(names):
            raise ValueError(
                f"{database}: SIFT extraction left {len(images)} of {len(names)} images "
                f"(not extracted: {missing[:5]}); is an image unreadable?"
            )
        if (
            [images[n].image_id for n in names]
            == [images[n].camera_id for n in names]
            == list(range(1, len(names) + 1))
        ):
            return False
        if db.num_matches() or len(cameras) != len(images):
            raise ValueError(f"{database}: renumbering needs a features-only database with one camera per image")
        rows = [
            (images[n], cameras[images[n].camera_id], db.read_keypoints(images[n].image_id),
             db.read_descriptors(images[n].image_id))
            for n in names
        ]  # fmt: skip
    finally:
        db.close()
    staged = database.with_name(database.name + ".ordered")
    staged.unlink(missing_ok=True)
    db = pycolmap.Database.open(staged)
    try:
        for i, (image, camera, keypoints, descriptors) in enumerate(rows, start=1):
            camera.camera_id = i
            db.write_camera(camera, use_camera_id=True)
            sensor = pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=i)
            rig = pycolmap.Rig()
            rig.rig_id = i
            rig.add_ref_sensor(sensor)
            db.write_rig(rig, use_rig_id=True)
            frame = pycolmap.Frame()
            frame.frame_id, frame.rig_id = i, i
            frame.add_data_id(pycolmap.data_t(sensor_id=sensor, id=i))
            db.write_frame(frame, use_frame_id=True)
            image.image_id, image.camera_id, image.frame_id = i, i, i
            db.write_image(image, use_image_id=True)
            db.write_keypoints(i, keypoints)
            db.write_descriptors(i, descriptors)
    finally:
        db.close()
    staged.replace(database)
    return True


def _match_job(job: tuple[str, str, float, int]) -> None:
    """Worker: COLMAP SIFT matching and geometric verification of the pairs listed in one file, one thread."""
    database, pair_file, max_ratio, seed = job
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 1
    matching.sift.max_ratio = max_ratio
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = pair_file
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = seed
    pycolmap.match_image_pairs(
        database, matching_options=matching, pairing_options=pairing, verification_options=verification
    )


def match_pairs(
    database: Path, pairs: list[tuple[str, str]], *, max_ratio: float, seed: int, workers: int, tmp: Path
) -> None:
    """COLMAP SIFT matching + verification of ``pairs`` (image names), the same in every run.

    COLMAP's matcher gives slightly different matches from run to run when it runs in several threads (on
    the demo, a few pairs in a thousand: 50 inliers instead of 34, 19 instead of none). So each of ``workers``
    processes matches a fixed share of the pairs in one thread, on its own copy of the database, and their
    matches and two-view geometries are copied into ``database``.
    """
    workers = max(1, min(workers, len(pairs) // 100))
    jobs = []
    for k in range(workers):
        share = pairs[k * len(pairs) // workers : (k + 1) * len(pairs) // workers]
        copy, pair_file = (database if workers == 1 else tmp / f"match-{k}.db"), tmp / f"pairs-{k}.txt"
        if copy != database:
            shutil.copy2(database, copy)
        pair_file.write_text("".join(f"{a} {b}\n" for a, b in share))
        jobs.append((str(copy), str(pair_file), max_ratio, seed))
    if workers == 1:
        _match_job(jobs[0])
        return
    ctx = multiprocessing.get_context("spawn")  # no fork of a process holding pycolmap/OpenMP threads
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        list(pool.map(_match_job, jobs))
    con = sqlite3.connect(database)
    try:
        for copy, *_ in jobs:
            con.execute("ATTACH DATABASE ? AS part", (copy,))
            con.execute("INSERT INTO matches SELECT * FROM part.matches")
            con.execute("INSERT INTO two_view_geometries SELECT * FROM part.two_view_geometries")
            con.commit()
            con.execute("DETACH DATABASE part")
            Path(copy).unlink()
    finally:
        con.close()


def _set_focal_priors(database: Path, manifest: pd.DataFrame) -> int:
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


def _panorama_focal_priors(database: Path, manifest: pd.DataFrame) -> dict:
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
    import cv2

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


def _write_position_priors(database: Path, manifest: pd.DataFrame, origin, cfg: ReconstructConfig) -> int:
    """GPS positions (ENU metres, height = origin + ``prior_height_m``) as the mapper's position priors."""
    rows = manifest.set_index("path")
    cov = np.diag([cfg.prior_sigma_m**2, cfg.prior_sigma_m**2, cfg.prior_sigma_up_m**2])
    n = 0
    db = pycolmap.Database.open(database)
    try:
        for image in db.read_all_images():
            if image.name not in rows.index:
                continue
            r = rows.loc[image.name]
            if not (np.isfinite(r["lat"]) and np.isfinite(r["lon"])):
                continue
            xyz = geodetic_to_enu(r["lat"], r["lon"], origin[2] + cfg.prior_height_m, origin)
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


# Incremental-mapper thresholds. "default": COLMAP's. "rig": for panorama rigs, whose frame poses rest on the
# correspondences of all their sensors together, so a frame is well determined with fewer inliers per image
# and a smaller initial triangulation angle (measured on montbenon-dev: docs/REGISTRATION.md).
MAPPER_PRESETS: dict[str, dict] = {
    "default": {},
    "rig": {
        "min_num_matches": 12,
        "mapper.init_min_num_inliers": 40,
        "mapper.abs_pose_min_num_inliers": 15,
        "mapper.init_min_tri_angle": 4.0,
        "mapper.abs_pose_min_inlier_ratio": 0.1,
    },
}


def apply_mapper_preset(opts: pycolmap.IncrementalPipelineOptions, preset: str) -> None:
    if preset not in MAPPER_PRESETS:
        raise ValueError(f"build.reconstruct.mapper_preset {preset!r} must be auto or one of {sorted(MAPPER_PRESETS)}")
    for key, value in MAPPER_PRESETS[preset].items():
        target = opts
        *path, leaf = key.split(".")
        for part in path:
            target = getattr(target, part)
        setattr(target, leaf, value)


def mapping_options(seed: int, num_threads: int) -> pycolmap.IncrementalPipelineOptions:
    opts = pycolmap.IncrementalPipelineOptions()
    opts.random_seed = seed
    opts.mapper.random_seed = seed
    opts.triangulation.random_seed = seed
    opts.num_threads = num_threads
    opts.min_model_size = 3
    return opts


def largest_model(models: dict) -> pycolmap.Reconstruction | None:
    if not models:
        return None
    return max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))


def _database_matches_images(database: Path, names: list[str]) -> bool:
    """True when ``database`` exists and holds exactly the images ``names`` (a matched database to reuse)."""
    if not database.exists():
        return False
    db = pycolmap.Database.open(database)
    try:
        have = {im.name for im in db.read_all_images()}
        matched = db.num_verified_image_pairs() > 0
    finally:
        db.close()
    if have != set(names):
        log.warning(f"reconstruct: {database} holds other images than the manifest: extracting afresh")
        return False
    return matched


def _map_incremental(database, layout, manifest, origin, cfg, rigs, n_priors, tmp: Path, rotations=None):
    """COLMAP's incremental mapper: (models by index, mapper preset used, None)."""
    log.info("reconstruct: incremental mapping")
    out = tmp / "models"
    out.mkdir()
    options = mapping_options(cfg.seed, cfg.map_threads)
    preset = cfg.mapper_preset if cfg.mapper_preset != "auto" else ("rig" if rigs.get("rigs") else "default")
    apply_mapper_preset(options, preset)
    if n_priors >= 3:
        options.use_prior_position = True
        options.use_robust_loss_on_prior_position = True  # GPS outliers must not bend the model
    return pycolmap.incremental_mapping(database, layout.dir, out, options=options), preset, None


def _map_known_poses(database, layout, manifest, origin, cfg, rigs, n_priors, tmp: Path, rotations=None):
    """Poses from GPS + heading, refined (known_poses.py): ({0: model}, "known_poses", diagnostics).

    ``rotations``: cam_from_enu of frames whose rotation is known better than from their recorded heading
    (``homography_rotations``); a rig frame starts at its reference frame's."""
    log.info("reconstruct: known-pose mapping (GPS + headings)")
    model, diag = reconstruct_known_poses(database, manifest, origin, cfg, rotations=rotations)
    return {0: model}, "known_poses", diag


# reconstruction back-ends (``build.reconstruct.mapper``; ``auto`` picks known_poses for georeferenced panoramas)
MAPPERS = {"incremental": _map_incremental, "known_poses": _map_known_poses}


def run(*, scene: SceneConfig, layout: SceneLayout, overwrite: bool = False) -> dict:
    cfg = scene.build.reconstruct
    manifest = read_manifest(layout, "contemporary")
    names = manifest["path"].tolist()
    if len(names) < 2:
        raise ReconstructionError(f"scene {scene.name}: {len(names)} contemporary image(s); SfM needs at least 2")
    layout.sfm_dir.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    pycolmap.set_random_seed(cfg.seed)

    mapper = cfg.mapper
    if mapper == "auto":
        mapper = "known_poses" if can_use_known_poses(manifest) else "incremental"
    if mapper not in MAPPERS:
        raise ValueError(f"build.reconstruct.mapper {cfg.mapper!r} must be auto or one of {sorted(MAPPERS)}")
    reuse = cfg.reuse_matches and _database_matches_images(layout.database, names)
    # A database left by an interrupted run may hold half of the features: start it afresh.
    if layout.database.exists() and not reuse:
        layout.database.unlink()
    t0 = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = cfg.camera_model
    origin = (scene.origin.lat, scene.origin.lon, scene.origin.alt)
    with tempfile.TemporaryDirectory(dir=layout.sfm_dir) as tmp:
        tmp_db = Path(tmp) / "database.db"
        if reuse:
            log.info(f"reconstruct: reusing the matched {layout.database} (reuse_matches)")
            shutil.copy2(layout.database, tmp_db)
        else:
            log.info(
                f"reconstruct: SIFT on {len(names)} images (≤ {cfg.max_num_features} features, "
                f"≤ {cfg.max_image_size} px)"
            )
            pycolmap.extract_features(
                tmp_db,
                layout.dir,
                image_names=names,
                camera_mode=pycolmap.CameraMode.PER_IMAGE,
                reader_options=reader,
                extraction_options=extraction_options(
                    max_image_size=cfg.max_image_size,
                    max_num_features=cfg.max_num_features,
                    num_threads=cfg.num_threads,
                ),
            )
            number_images_in_order(tmp_db, names)
        n_focal = _set_focal_priors(tmp_db, manifest)
        n_priors = _write_position_priors(tmp_db, manifest, origin, cfg) if cfg.pose_priors and not reuse else 0
        times["extract_s"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        method, pairs = choose_pairs(manifest, names, cfg, origin)
        if not reuse:
            with atomic_path(layout.pairs) as p:
                p.write_text("".join(f"{a} {b}\n" for a, b in sorted(pairs)))
            log.info(f"reconstruct: matching {len(pairs)} pairs ({method})")
            match_pairs(
                tmp_db,
                sorted(pairs),
                max_ratio=cfg.pano_match_max_ratio if method == "pano" else cfg.match_max_ratio,
                seed=cfg.seed,
                workers=(os.cpu_count() or 1) if cfg.num_threads < 1 else cfg.num_threads,
                tmp=Path(tmp),
            )
        times["match_s"] = time.perf_counter() - t0
        pano_focal = {}
        panoramic = method == "pano" or mapper == "known_poses"  # known poses need rigs and a focal length
        if cfg.focal_from_panoramas and panoramic:
            pano_focal = _panorama_focal_priors(tmp_db, manifest)
            log.info(f"reconstruct: focal self-calibration from panoramas: {pano_focal}")
        rigs, rotations = {}, {}
        if (cfg.pano_rigs and method == "pano") or mapper == "known_poses":
            headings = missing_headings(tmp_db, manifest) if cfg.estimate_missing_headings else {}
            averaged = None
            if cfg.rotations_from_homographies:
                rotations, averaged = homography_rotations(tmp_db, manifest, min_inliers=cfg.sibling_min_inliers)
            elif cfg.rotations_from_best_sibling:
                rotations = sibling_rotations(tmp_db, manifest, min_inliers=cfg.sibling_min_inliers)
            rigs = write_pano_rigs(tmp_db, manifest, headings, rotations, override_recorded=averaged is not None)
            rigs["headings_from_homographies"] = len(headings)
            rigs["rotations_from_best_sibling"] = len(rotations) if averaged is None else 0
            rigs["rotations_from_homographies"] = averaged
            log.info(f"reconstruct: panoramas as camera rigs: {rigs}")

        t0 = time.perf_counter()
        map_db, learned_info = tmp_db, None
        if cfg.features not in ("sift", "aliked-lightglue"):
            raise ValueError(f"build.reconstruct.features {cfg.features!r} must be sift or aliked-lightglue")
        if cfg.features == "aliked-lightglue" and mapper != "known_poses":
            log.warning(
                "reconstruct: learned contemporary matching needs the known-pose mapper (frames with GPS and "
                f"heading); this scene maps with {mapper!r} on SIFT, and the register stage triangulates its "
                "learned matches from the model's poses"
            )
            cfg = dataclasses.replace(cfg, features="sift")
        if cfg.features == "aliked-lightglue":
            from histscene.build.learned import match_contemporary

            map_db = Path(tmp) / "learned.db"
            learned_info = match_contemporary(tmp_db, map_db, layout, manifest, origin, cfg, scene.build.register)
            times["learned_match_s"] = time.perf_counter() - t0
            cfg = dataclasses.replace(cfg, known_pose_guided_matching=False)  # SIFT descriptors: not in this database
        t0 = time.perf_counter()
        models, preset, known = MAPPERS[mapper](
            map_db, layout, manifest, origin, cfg, rigs, n_priors, Path(tmp), rotations=rotations
        )
        times["map_s"] = time.perf_counter() - t0
        model = largest_model(models)
        if model is None or model.num_reg_images() < 2:
            raise ReconstructionError(
                f"scene {scene.name}: SfM produced no model from {len(names)} images and {len(pairs)} pairs "
                f"({method} pairing). The images may not overlap, or have too little texture."
            )
        # publish: database, then the model folder (renamed into place whole)
        shutil.move(tmp_db, layout.database)
        if learned_info is not None:
            shutil.move(map_db, layout.learned_database)
        staged = Path(tmp) / "model"
        staged.mkdir()
        model.write_binary(str(staged))
        if layout.model_dir.exists():
            shutil.rmtree(layout.model_dir)
        staged.rename(layout.model_dir)

    sizes = sorted((m.num_reg_images() for m in models.values()), reverse=True)
    summary = {
        "images": len(names),
        "registered": model.num_reg_images(),
        "registered_fraction": model.num_reg_images() / len(names),
        "models": len(models),
        "model_sizes": sizes,
        "points3D": model.num_points3D(),
        "mean_reprojection_error_px": model.compute_mean_reprojection_error(),
        "mean_track_length": model.compute_mean_track_length(),
        "pairing": method,
        "pairs": len(pairs),
        "match_max_ratio": cfg.pano_match_max_ratio if method == "pano" else cfg.match_max_ratio,
        "images_with_focal_prior": n_focal,
        "panorama_focal": pano_focal,
        "images_with_position_prior": n_priors,
        "rigs": rigs,
        "mapper_preset": preset,
        "mapper": mapper,
        "reused_matches": reuse,
        "known_poses": known,
        "features": cfg.features,
        "learned_matching": learned_info,
        "seconds": {k: round(v, 2) for k, v in times.items()},
    }
    write_json(layout.reconstruct_report, summary)
    log.info(
        f"reconstruct: {model.num_reg_images()}/{len(names)} images in the largest of {len(models)} model(s), "
        f"{model.num_points3D()} points, mean reprojection error {summary['mean_reprojection_error_px']:.2f} px"
    )
    return summary


def load_model(layout: SceneLayout, frame: str = "enu") -> pycolmap.Reconstruction:
    """The scene's SfM model, in the ENU frame (after align) or the model's own frame."""
    path = layout.enu_model_dir if frame == "enu" else layout.model_dir
    if not (path / "images.bin").exists():
        stage = "align" if frame == "enu" else "reconstruct"
        raise FileNotFoundError(f"{path} has no COLMAP model: run the {stage} stage first")
    return pycolmap.Reconstruction(str(path))
