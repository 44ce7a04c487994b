"""SIFT extraction and matching of the contemporary images into the COLMAP database, the same in every run."""

from __future__ import annotations

import logging
import multiprocessing
import shutil
import sqlite3
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pycolmap

log = logging.getLogger("histscene.reconstruct")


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


def database_matches_images(database: Path, names: list[str]) -> bool:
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
