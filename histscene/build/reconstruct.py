"""Stage *reconstruct*: SIFT structure-from-motion of the contemporary images with pycolmap.

SIFT extraction -> pair selection -> matching with geometric verification -> incremental mapping; the largest
model is written to ``sfm/model`` (COLMAP binary, the model's own arbitrary frame). Pair selection: exhaustive
matching costs O(n²) and is already minutes on two cores for ~200 images with 2 k features, so ``auto`` matches
exhaustively only up to ``exhaustive_max_images``; frames cut from panoramas (several images per pano id or per
identical GPS position) get stitch-aware ``pano`` pairs (``histscene/build/rigs.py``); other images are paired
with their GPS neighbours (plus sequential neighbours for images without GPS).

Options measured in docs/REGISTRATION.md: ``pano.focal_from_panoramas`` (each frame's focal length from the
pure-rotation homographies inside its panorama, set as a prior) and ``priors.enabled`` (GPS positions as
position priors of the incremental mapper: ``use_prior_position``).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path

import pycolmap

from histscene.build.ingest import read_manifest
from histscene.build.known_poses import can_use_known_poses, reconstruct_known_poses
from histscene.build.learned.choice import scene_choice
from histscene.build.pairing import choose_pairs
from histscene.build.pano_rotations import homography_rotations, missing_headings, sibling_rotations
from histscene.build.priors import panorama_focal_priors, set_focal_priors, write_position_priors
from histscene.build.rigs import heading_drift, write_pano_rigs
from histscene.build.sfm_features import (
    database_matches_images,
    extraction_options,
    match_pairs,
    number_images_in_order,
)
from histscene.config import SceneConfig
from histscene.errors import HistsceneError
from histscene.layout import SceneLayout, atomic_path, write_json

log = logging.getLogger("histscene.reconstruct")


class ReconstructionError(HistsceneError):
    """SfM produced no usable model; the message says what was tried."""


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


def _map_by_known_poses(database, layout, manifest, origin, cfg, rigs, n_priors, tmp: Path, rotations=None):
    """Poses from GPS + heading, refined (known_poses.py): ({0: model}, "known_poses", diagnostics).

    ``rotations``: cam_from_enu of frames whose rotation is known better than from their recorded heading
    (``homography_rotations``); a rig frame starts at its reference frame's."""
    log.info("reconstruct: known-pose mapping (GPS + headings)")
    model, diag = reconstruct_known_poses(database, manifest, origin, cfg, rotations=rotations)
    # the incremental mapper colours its points from the images; this path must too, or every render of the
    # sparse points is black and pose validation cannot score a photo
    model.extract_colors_for_all_images(str(layout.dir))
    diag["points_coloured"] = sum(1 for p in model.points3D.values() if any(int(c) for c in p.color))
    return {0: model}, "known_poses", diag


# reconstruction back-ends (``build.reconstruct.mapper``; ``auto`` picks known_poses for georeferenced panoramas)
MAPPERS = {"incremental": _map_incremental, "known_poses": _map_by_known_poses}


def check(*, scene: SceneConfig) -> None:
    """Before anything is written: the features resolve (``auto`` against the installed weights), and learned
    matching asked for by name has its checkpoint files."""
    scene_choice(scene)
    if scene.build.reconstruct.features == "aliked-lightglue":
        from histscene.build.learned.weights import weight_paths

        weight_paths(scene.build.register)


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
    choice = scene_choice(scene)
    cfg = dataclasses.replace(cfg, features=choice.reconstruct(mapper))
    if choice.warning and choice.requested_reconstruct == "auto" and mapper == "known_poses":
        log.warning(f"reconstruct: {choice.warning}")
    reuse = cfg.reuse_matches and database_matches_images(layout.database, names)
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
        n_focal = set_focal_priors(tmp_db, manifest)
        n_priors = write_position_priors(tmp_db, manifest, origin, cfg) if cfg.priors.enabled and not reuse else 0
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
                max_ratio=cfg.pano.match_max_ratio if method == "pano" else cfg.match_max_ratio,
                seed=cfg.seed,
                workers=(os.cpu_count() or 1) if cfg.num_threads < 1 else cfg.num_threads,
                tmp=Path(tmp),
            )
        times["match_s"] = time.perf_counter() - t0
        pano_focal = {}
        panoramic = method == "pano" or mapper == "known_poses"  # known poses need rigs and a focal length
        if cfg.pano.focal_from_panoramas and panoramic:
            pano_focal = panorama_focal_priors(tmp_db, manifest)
            log.info(f"reconstruct: focal self-calibration from panoramas: {pano_focal}")
        rigs, rotations = {}, {}
        if (cfg.pano.rigs and method == "pano") or mapper == "known_poses":
            headings = missing_headings(tmp_db, manifest) if cfg.pano.estimate_missing_headings else {}
            averaged = None
            if cfg.pano.rotations_from_homographies:
                rotations, averaged = homography_rotations(tmp_db, manifest, min_inliers=cfg.pano.sibling_min_inliers)
            elif cfg.pano.rotations_from_best_sibling:
                rotations = sibling_rotations(tmp_db, manifest, min_inliers=cfg.pano.sibling_min_inliers)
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
            # guided re-matching compares SIFT descriptors, which this database does not hold
            cfg = dataclasses.replace(cfg, known_poses=dataclasses.replace(cfg.known_poses, guided_matching=False))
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
        heading_check = None
        if mapper == "known_poses":  # the model is in the ENU frame: its headings can be read off
            heading_check = heading_drift(model, manifest, max_p90_deg=cfg.known_poses.max_heading_drift_deg)
            if heading_check and heading_check["flagged"]:
                log.warning(
                    f"reconstruct: the model's frames face {heading_check['p90_deg']:.1f}° (p90) from their recorded "
                    f"headings, beyond {heading_check['bound_p90_deg']:g}°: the rig rotations drifted"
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
        "match_max_ratio": cfg.pano.match_max_ratio if method == "pano" else cfg.match_max_ratio,
        "images_with_focal_prior": n_focal,
        "panorama_focal": pano_focal,
        "images_with_position_prior": n_priors,
        "rigs": rigs,
        "mapper_preset": preset,
        "mapper": mapper,
        "reused_matches": reuse,
        "known_poses": known,
        "heading_check": heading_check,
        "features": cfg.features,
        "features_choice": choice.to_json(),
        "learned_matching": learned_info,
        "seconds": {k: round(v, 2) for k, v in times.items()},
    }
    write_json(layout.reconstruct_report, summary)
    log.info(
        f"reconstruct: {model.num_reg_images()}/{len(names)} images in the largest of {len(models)} model(s), "
        f"{model.num_points3D()} points, mean reprojection error {summary['mean_reprojection_error_px']:.2f} px"
    )
    return summary
