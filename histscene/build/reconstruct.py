"""Stage *reconstruct*: SIFT structure-from-motion of the contemporary images with pycolmap.

SIFT extraction -> pair selection -> matching with geometric verification -> incremental mapping; the largest
model is written to ``sfm/model`` (COLMAP binary, the model's own arbitrary frame). Pair selection: exhaustive
matching costs O(n²) and is already minutes on two cores for ~200 images with 2 k features, so ``auto`` matches
exhaustively only up to ``exhaustive_max_images`` and otherwise pairs each image with its GPS neighbours
(plus sequential neighbours for images without GPS).
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap

from histscene.build.ingest import read_manifest
from histscene.config import ReconstructConfig, SceneConfig
from histscene.geometry import geodetic_to_enu
from histscene.layout import SceneLayout, atomic_path, write_json

log = logging.getLogger("histscene.reconstruct")


class ReconstructionError(RuntimeError):
    """SfM produced no usable model; the message says what was tried."""


def extraction_options(
    *, max_image_size: int, max_num_features: int, **sift
) -> pycolmap.FeatureExtractionOptions:
    opts = pycolmap.FeatureExtractionOptions()
    opts.max_image_size = max_image_size
    opts.sift.max_num_features = max_num_features
    for k, v in sift.items():
        setattr(opts.sift, k, v)
    return opts


def spatial_pairs(
    names: list[str], enu: np.ndarray, *, neighbours: int, max_distance_m: float
) -> set[tuple[str, str]]:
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
    if method == "auto":
        if len(names) <= cfg.exhaustive_max_images:
            method = "exhaustive"
        elif has_gps.mean() >= 0.5:
            method = "spatial"
        else:
            method = "sequential"
    if method == "exhaustive":
        return method, exhaustive_pairs(names)
    if method == "spatial":
        enu = np.full((len(names), 3), np.nan)
        ok = has_gps.to_numpy()
        enu[ok] = geodetic_to_enu(
            manifest["lat"][ok], manifest["lon"][ok], np.zeros(ok.sum()) + origin[2], origin
        )
        return method, spatial_pairs(
            names, enu, neighbours=cfg.spatial_neighbours, max_distance_m=cfg.spatial_max_distance_m
        )
    if method == "sequential":
        return method, sequential_pairs(names, cfg.spatial_neighbours)
    raise ValueError(
        f"build.reconstruct.pairing {cfg.pairing!r} must be auto, exhaustive, spatial or sequential"
    )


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
            cam = db.read_camera(image.camera_id)
            params = np.array(cam.params)
            for i in cam.focal_length_idxs():
                params[i] = f
            cam.params = params
            cam.has_prior_focal_length = True
            db.update_camera(cam)
            n += 1
    finally:
        db.close()
    return n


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


def run(*, scene: SceneConfig, layout: SceneLayout, overwrite: bool = False) -> dict:
    cfg = scene.build.reconstruct
    manifest = read_manifest(layout, "contemporary")
    names = manifest["path"].tolist()
    if len(names) < 2:
        raise ReconstructionError(
            f"scene {scene.name}: {len(names)} contemporary image(s); SfM needs at least 2"
        )
    layout.sfm_dir.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    pycolmap.set_random_seed(cfg.seed)

    # A database left by an interrupted run may hold half of the features: start it afresh.
    if layout.database.exists():
        layout.database.unlink()
    t0 = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = cfg.camera_model
    log.info(
        f"reconstruct: SIFT on {len(names)} images (≤ {cfg.max_num_features} features, ≤ {cfg.max_image_size} px)"
    )
    with tempfile.TemporaryDirectory(dir=layout.sfm_dir) as tmp:
        tmp_db = Path(tmp) / "database.db"
        pycolmap.extract_features(
            tmp_db,
            layout.dir,
            image_names=names,
            camera_mode=pycolmap.CameraMode.PER_IMAGE,
            reader_options=reader,
            extraction_options=extraction_options(
                max_image_size=cfg.max_image_size, max_num_features=cfg.max_num_features
            ),
        )
        n_focal = _set_focal_priors(tmp_db, manifest)
        times["extract_s"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        origin = (scene.origin.lat, scene.origin.lon, scene.origin.alt)
        method, pairs = choose_pairs(manifest, names, cfg, origin)
        with atomic_path(layout.pairs) as p:
            p.write_text("".join(f"{a} {b}\n" for a, b in sorted(pairs)))
        log.info(f"reconstruct: matching {len(pairs)} pairs ({method})")
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = cfg.num_threads
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(layout.pairs)
        pycolmap.match_image_pairs(tmp_db, matching_options=matching, pairing_options=pairing)
        times["match_s"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        log.info("reconstruct: incremental mapping")
        out = Path(tmp) / "models"
        out.mkdir()
        models = pycolmap.incremental_mapping(
            tmp_db, layout.dir, out, options=mapping_options(cfg.seed, cfg.num_threads)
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
        "images_with_focal_prior": n_focal,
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
