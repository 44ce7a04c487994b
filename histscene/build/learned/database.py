"""Reconstruct side of the learned features: LightGlue matches of overlapping contemporary frames, written as a
COLMAP database for the known-pose mapping."""

from __future__ import annotations

import itertools
import logging
import shutil
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap
from tqdm import tqdm

from histscene.build.learned.matcher import Features, LearnedMatcher, cached_features, features_tag, verified_match
from histscene.build.rigs import duplicate_primary, heading_ranges, pano_groups
from histscene.config import RegisterConfig
from histscene.layout import SceneLayout, atomic_path

log = logging.getLogger("histscene.build.learned")


def overlap_pairs(
    manifest: pd.DataFrame, centres: dict[str, np.ndarray], *, max_distance_m: float, depths_m=(6.0, 12.0, 20.0, 35.0)
) -> list[tuple[str, str]]:
    """Pairs of frames in different panoramas whose views overlap, from GPS centres and headings.

    ``centres``: panorama group -> (3,) ENU centre. A frame's view is sampled at ``depths_m`` along its heading
    and at ±⅓ of its horizontal field of view; two frames overlap when a sample of either lies inside the
    other's field of view (grown by 10°) and within ``max_distance_m`` of it. A frame with a heading range
    counts as facing all of it; frames without heading, duplicates and frames without GPS take no part.
    """
    groups, ranges, dups = pano_groups(manifest), heading_ranges(manifest), duplicate_primary(manifest)
    views = []
    for row in manifest.itertuples():
        centre = centres.get(groups[row.path])
        if row.path in dups or centre is None:
            continue
        hfov = 2 * np.degrees(np.arctan(row.width / (2 * row.focal_px))) if row.focal_px > 0 else 60.0
        if row.path in ranges:
            lo, hi = ranges[row.path]
            headings = lo + np.linspace(0, (hi - lo) % 360, 5)
        elif np.isfinite(row.compass_deg):
            headings = np.array([row.compass_deg])
        else:
            continue
        views.append((row.path, groups[row.path], centre[:2], headings, hfov))

    def samples(view):
        _, _, c, headings, hfov = view
        out = []
        for h in headings:
            for dh in (-hfov / 3, 0.0, hfov / 3):
                a = np.radians(h + dh)
                out += [c + d * np.array([np.sin(a), np.cos(a)]) for d in depths_m]
        return np.array(out)

    def sees(view, pts):
        _, _, c, headings, hfov = view
        d = pts - c
        dist = np.linalg.norm(d, axis=1)
        bearing = np.degrees(np.arctan2(d[:, 0], d[:, 1]))
        off = np.min(np.abs((bearing[:, None] - headings[None] + 180) % 360 - 180), axis=1)
        return bool(np.any((off <= hfov / 2 + 10) & (dist <= max_distance_m) & (dist > 1.0)))

    pts = [samples(v) for v in views]
    pairs = []
    for i, j in itertools.combinations(range(len(views)), 2):
        a, b = views[i], views[j]
        if a[1] == b[1] or np.linalg.norm(a[2] - b[2]) > max_distance_m:
            continue
        if sees(b, pts[i]) or sees(a, pts[j]):
            pairs.append((a[0], b[0]))
    return pairs


def learned_database(
    source: Path,
    target: Path,
    features: dict[str, Features],
    matches: dict[tuple[str, str], np.ndarray],
) -> dict:
    """A copy of the SIFT ``source`` database (cameras, rigs, frames, images) with learned features instead.

    ``features``: image name -> Features (every image of the database; duplicates carry their primary's);
    ``matches``: (name1, name2) -> (M, 2) verified keypoint index pairs, written as the pair's matches and as
    its two-view geometry (UNCALIBRATED: the known-pose mapping triangulates them with the poses it has).
    Written to a temporary file and renamed, so ``target`` is whole or absent.
    """
    with atomic_path(target) as tmp:
        shutil.copyfile(source, tmp)
        db = pycolmap.Database.open(tmp)
        try:
            ids = {im.name: im.image_id for im in db.read_all_images()}
            missing = sorted(set(ids) - set(features))
            if missing:
                raise ValueError(f"learned features missing for {len(missing)} database images, e.g. {missing[0]}")
            with pycolmap.DatabaseTransaction(db):
                db.clear_two_view_geometries()
                db.clear_matches()
                db.clear_descriptors()
                db.clear_keypoints()
                for name, image_id in ids.items():
                    f = features[name]
                    db.write_keypoints(image_id, f.kp.astype(np.float32))
                    q = np.clip(np.round(f.desc * 512 + 128), 0, 255).astype(np.uint8)
                    undefined = pycolmap.FeatureExtractorType.UNDEFINED
                    db.write_descriptors(image_id, pycolmap.FeatureDescriptors(undefined, q))
                n = 0
                for (a, b), m in matches.items():
                    i1, i2 = ids[a], ids[b]
                    if i1 > i2:
                        i1, i2, m = i2, i1, m[:, ::-1]
                    m = np.ascontiguousarray(m, dtype=np.uint32)
                    db.write_matches(i1, i2, m)
                    geom = pycolmap.TwoViewGeometry()
                    geom.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
                    geom.inlier_matches = m
                    db.write_two_view_geometry(i1, i2, geom)
                    n += len(m)
        finally:
            db.close()
    return {"pairs": len(matches), "matches": n}


def match_contemporary(
    source_db: Path,
    target_db: Path,
    layout: SceneLayout,
    manifest: pd.DataFrame,
    origin: tuple[float, float, float],
    cfg,
    register_cfg: RegisterConfig,
) -> dict:
    """Learned features + matches of the contemporary frames, as a database for the known-pose mapping.

    ``source_db``: the matched SIFT database (cameras, rigs and frames are copied from it); pairs from
    :func:`overlap_pairs`; each pair's LightGlue matches verified by a fundamental-matrix RANSAC
    (``register_cfg.verify_max_error_px``) and kept with ≥ ``cfg.learned.min_pair_inliers`` inliers.
    """
    from histscene.build.known_poses import group_gps_centres

    t0 = time.perf_counter()
    matcher = LearnedMatcher(register_cfg)
    dups = duplicate_primary(manifest)
    feats: dict[str, Features] = {}
    for name in tqdm([n for n in manifest["path"] if n not in dups], desc="learned features", unit="img", disable=None):
        feats[name] = cached_features(layout, name, matcher)
    for dup, primary in dups.items():
        feats[dup] = feats[primary]
    extract_s = time.perf_counter() - t0
    _, centres = group_gps_centres(manifest, origin, cfg.known_poses.height_m)
    pairs = overlap_pairs(manifest, centres, max_distance_m=cfg.learned.pair_max_distance_m)
    log.info(f"reconstruct: LightGlue on {len(pairs)} pairs of overlapping views in different panoramas")
    t0 = time.perf_counter()
    matches: dict[tuple[str, str], np.ndarray] = {}
    # verified matches per pair, cached (an interrupted build resumes; other settings: another folder)
    key = f"{register_cfg.learned.max_keypoints}-{register_cfg.learned.max_side}-{register_cfg.verify_max_error_px:g}"
    cache = layout.learned_features / f"pairs-{key}"
    cache.mkdir(parents=True, exist_ok=True)
    for a, b in tqdm(pairs, desc="LightGlue (contemporary)", unit="pair", disable=None):
        path = cache / f"{Path(a).stem}__{Path(b).stem}.npy"
        if path.exists():
            m = np.load(path)
        else:
            _, m = verified_match(matcher, feats[a], feats[b], register_cfg.verify_max_error_px)
            with atomic_path(path) as tmp, open(tmp, "wb") as fh:
                np.save(fh, m)
        if len(m) >= cfg.learned.min_pair_inliers:
            matches[(a, b)] = m
    info = learned_database(source_db, target_db, feats, matches)
    counts = [len(m) for m in matches.values()]
    return {
        **info,
        "features_tag": features_tag(register_cfg),
        "candidate_pairs": len(pairs),
        "median_inliers_per_pair": float(np.median(counts)) if counts else 0.0,
        "weights": matcher.weights,
        "device": str(matcher.device),
        "extract_s": round(extract_s, 2),
        "match_s": round(time.perf_counter() - t0, 2),
    }
