"""Known-pose reconstruction of georeferenced panoramas: triangulate from GPS + heading, then refine.

Street View style frames come with a GPS position, a heading and a panorama id. Incremental mapping has to
discover every pose from the matches, and on weak inter-panorama matches (real photospheres: tens of verified
inliers per pair, watermarks) it falls apart into fragments or collapses. Here the poses are *given* and only
corrected:

1. every panorama is one rig frame (``rigs.write_pano_rigs``: sensors rotated by their heading differences,
   level cameras) whose initial pose is its GPS position (ENU metres about the scene origin, at an assumed
   camera height) and the heading of its reference frame (``rigs.cam_from_enu_heading``);
2. the database's verified matches are triangulated with these poses held fixed, first with a loose angular
   tolerance (GPS is metres off);
3. bundle adjustment with the rig poses free, sensor-from-rig and the intrinsics (focal prior of the
   panorama self-calibration) fixed, Cauchy loss; outlier points are filtered, tracks completed, merged and
   retriangulated with tightening thresholds, ``known_pose_rounds`` times;
4. frames without a heading (a heading range in the source) are registered by PnP against the triangulated
   points (COLMAP's incremental registration continuing from this model); duplicates of a registered frame
   take its pose;
5. rig frames whose images end up with fewer than ``known_pose_min_frame_points`` observations keep no pose
   (nothing supports them beyond GPS).

All poses are ``cam_from_world`` (OpenCV axes) in a frame that starts as ENU; bundle adjustment moves the
gauge a little, so the align stage fits the GPS again and reports the residual. The diagnostics include the
spread of the panorama centres against their GPS positions (a collapsed model shows a small ratio).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap
from tqdm import tqdm

from histscene.build.rigs import cam_from_enu_heading, duplicate_primary, pano_groups
from histscene.config import ReconstructConfig
from histscene.geometry import geodetic_to_enu, umeyama

log = logging.getLogger("histscene.known_poses")


def can_use_known_poses(manifest: pd.DataFrame) -> bool:
    """True when frames come from panoramas (several frames per group) with GPS and headings.

    Requires a ``pano_id`` (``extra``) for at least half of the frames and finite ``compass_deg``, ``lat``
    and ``lon`` for at least half of them; the synthetic demo (no headings) does not qualify.
    """
    if len(manifest) == 0 or "compass_deg" not in manifest:
        return False
    groups = pano_groups(manifest)
    with_pano = np.mean([g.startswith("pano:") for g in groups.values()])
    posed = (manifest["compass_deg"].notna() & manifest["lat"].notna() & manifest["lon"].notna()).mean()
    return bool(with_pano >= 0.5 and posed >= 0.5)


def _initial_rig_poses(
    recon: pycolmap.Reconstruction, manifest: pd.DataFrame, origin, height_m: float
) -> dict[int, np.ndarray]:
    """frame_id -> (3,) ENU centre (metres) for every frame whose reference image has GPS and a heading.

    Sets the frame's ``rig_from_world`` (rig = its reference sensor) and registers it in ``recon``.
    """
    rows = manifest.set_index("path")
    groups = pano_groups(manifest)
    centres_by_group: dict[str, list[np.ndarray]] = {}
    for path, row in rows.iterrows():
        if np.isfinite(row["lat"]) and np.isfinite(row["lon"]):
            xyz = geodetic_to_enu(row["lat"], row["lon"], origin[2] + height_m, origin)
            centres_by_group.setdefault(groups[path], []).append(np.asarray(xyz, float).reshape(3))
    group_centre = {g: np.mean(v, axis=0) for g, v in centres_by_group.items()}
    out: dict[int, np.ndarray] = {}
    for frame_id, frame in recon.frames.items():
        ref_cam = frame.rig.ref_sensor_id.id
        ref = [recon.images[i] for i in _image_ids(frame) if recon.images[i].camera_id == ref_cam]
        if not ref or ref[0].name not in rows.index:
            continue
        name = ref[0].name
        heading = rows.loc[name, "compass_deg"]
        centre = group_centre.get(groups[name])
        if centre is None or not np.isfinite(heading):
            continue
        r = cam_from_enu_heading(float(heading))
        frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(r), -r @ centre)
        recon.register_frame(frame_id)
        out[frame_id] = centre
    return out


def _ba_options(cfg: ReconstructConfig, *, refine_rotation: bool = True) -> pycolmap.BundleAdjustmentOptions:
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = cfg.known_pose_refine_focal
    ba.refine_principal_point = False
    ba.refine_extra_params = False
    ba.refine_sensor_from_rig = False
    ba.refine_rig_from_world = True
    ba.constant_rig_from_world_rotation = not refine_rotation
    ba.print_summary = False
    ba.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    ba.ceres.loss_function_scale = 2.0  # px: residuals beyond a few px are down-weighted
    ba.ceres.solver_options.max_num_iterations = 50
    ba.ceres.solver_options.num_threads = cfg.num_threads
    return ba


def _tri_options(angle_deg: float, reproj_px: float, seed: int) -> pycolmap.IncrementalTriangulatorOptions:
    tri = pycolmap.IncrementalTriangulatorOptions()
    tri.create_max_angle_error = angle_deg
    tri.continue_max_angle_error = angle_deg
    tri.merge_max_reproj_error = reproj_px
    tri.complete_max_reproj_error = reproj_px
    tri.re_max_angle_error = max(angle_deg, 5.0)
    tri.ignore_two_view_tracks = False  # inter-panorama matches are weak: most tracks have two views
    tri.random_seed = seed
    return tri


def _mapper_options(cfg: ReconstructConfig, reproj_px: float) -> pycolmap.IncrementalMapperOptions:
    opts = pycolmap.IncrementalMapperOptions()
    opts.filter_max_reproj_error = reproj_px
    opts.filter_min_tri_angle = cfg.known_pose_min_tri_angle_deg
    opts.abs_pose_min_num_inliers = cfg.known_pose_pnp_min_inliers
    opts.abs_pose_min_inlier_ratio = 0.1
    opts.abs_pose_refine_focal_length = False
    opts.abs_pose_refine_extra_params = False
    opts.num_threads = cfg.num_threads
    opts.random_seed = cfg.seed
    return opts


def _image_ids(frame: pycolmap.Frame) -> list[int]:
    return [int(d.id) for d in frame.image_ids]


def _frame_points(recon: pycolmap.Reconstruction, frame_id: int) -> int:
    return sum(recon.images[i].num_points3D for i in _image_ids(recon.frames[frame_id]))


def _drop_frame(recon: pycolmap.Reconstruction, frame_id: int) -> None:
    """Remove a frame's observations (and the points left with < 2 views), then its pose."""
    for image_id in _image_ids(recon.frames[frame_id]):
        image = recon.images[image_id]
        for p2d in image.get_observation_point2D_idxs():
            point_id = image.points2D[p2d].point3D_id
            if not recon.exists_point3D(point_id):
                continue
            if recon.points3D[point_id].track.length() <= 2:
                recon.delete_point3D(point_id)
            else:
                recon.delete_observation(image_id, p2d)
    recon.deregister_frame(frame_id)


def _group_centres(recon: pycolmap.Reconstruction, manifest: pd.DataFrame, gps: dict[int, np.ndarray]) -> dict:
    """Panorama group -> (3,) current centre of its registered rig frame (model frame ≈ ENU metres)."""
    groups = pano_groups(manifest)
    reg = set(recon.reg_frame_ids())
    out = {}
    for frame_id in gps:
        if frame_id in reg:
            ref = recon.images[_image_ids(recon.frames[frame_id])[0]]
            out[groups.get(ref.name, "")] = np.asarray(ref.projection_center(), float)
    return out


def _centre_spread(recon: pycolmap.Reconstruction, gps: dict[int, np.ndarray]) -> dict:
    """Registered rig centres against their GPS centres (metres): displacement after the best similarity,
    and the ratio of the centres' horizontal spread to the GPS spread after it (≈ 1: no collapse)."""
    reg = set(recon.reg_frame_ids())
    ids = [f for f in gps if f in reg]
    if len(ids) < 3:
        return {"frames": len(ids)}
    model = np.array([recon.frames[f].rig_from_world.inverse().translation for f in ids])
    target = np.array([gps[f] for f in ids])
    sim = umeyama(model, target, with_scale=True)
    moved = sim.apply(model)
    d = np.linalg.norm((moved - target)[:, :2], axis=1)
    raw = np.linalg.norm((model - target)[:, :2], axis=1)
    spread_model = float(np.sqrt(((model - model.mean(0))[:, :2] ** 2).sum(1).mean()))
    spread_gps = float(np.sqrt(((target - target.mean(0))[:, :2] ** 2).sum(1).mean()))
    return {
        "frames": len(ids),
        "displacement_from_gps_m": {"median": float(np.median(raw)), "max": float(raw.max())},
        "residual_after_similarity_m": {"median": float(np.median(d)), "max": float(d.max())},
        "similarity_scale": float(sim.scale),
        "spread_ratio": spread_model / spread_gps if spread_gps > 0 else float("nan"),
        "gps_spread_m": spread_gps,
    }


def _refine(mapper, recon, cfg: ReconstructConfig, rounds: list[tuple[float, float]], log_tag: str) -> None:
    """Rounds of (bundle adjustment, filtering, track completion/merging, retriangulation)."""
    for angle, reproj in rounds:
        tri = _tri_options(angle, reproj, cfg.seed)
        opts = _mapper_options(cfg, reproj)
        n_filtered = mapper.filter_points(opts)  # first drop what the current poses cannot explain
        mapper.adjust_global_bundle(opts, _ba_options(cfg))
        n_filtered += mapper.filter_points(opts)
        n_merged = mapper.complete_and_merge_tracks(tri)
        n_re = mapper.retriangulate(tri)
        log.info(
            f"{log_tag}: BA at {angle}°/{reproj} px: filtered {n_filtered}, completed/merged {n_merged}, "
            f"retriangulated {n_re}; {recon.num_points3D()} points"
        )


def reconstruct_known_poses(
    database: Path, manifest: pd.DataFrame, origin: tuple[float, float, float], cfg: ReconstructConfig
) -> tuple[pycolmap.Reconstruction, dict]:
    """Known-pose reconstruction (module docstring) from a matched database whose rigs/frames are written.

    ``manifest``: the contemporary manifest (paths = database image names; ``lat``, ``lon``, ``compass_deg``,
    ``extra.pano_id``, ``sha256``); ``origin``: scene origin (lat °, lon °, alt m). Returns the model (poses
    ``cam_from_world``, frame ≈ ENU metres) and diagnostics.
    """
    db = pycolmap.Database.open(database)
    try:
        cache_opts = pycolmap.DatabaseCacheOptions()
        cache_opts.min_num_matches = cfg.known_pose_min_matches
        cache_opts.ignore_watermarks = True  # "Google"/author credits in the corners match across panoramas
        cache = pycolmap.DatabaseCache.create(db, cache_opts)
    finally:
        db.close()
    mapper = pycolmap.IncrementalMapper(cache)
    recon = pycolmap.Reconstruction()
    mapper.begin_reconstruction(recon)
    gps = _initial_rig_poses(recon, manifest, origin, cfg.known_pose_height_m)
    if len(gps) < 2:
        raise ValueError(
            f"{database}: known-pose mapping needs ≥ 2 frames with GPS and heading, found {len(gps)} "
            "(manifest columns lat, lon, compass_deg)"
        )
    initial = _centre_spread(recon, gps)

    tri = _tri_options(cfg.known_pose_initial_angle_deg, cfg.known_pose_initial_angle_deg * 2, cfg.seed)
    for image_id in tqdm(sorted(recon.reg_image_ids()), desc="triangulate (known poses)", leave=False):
        mapper.triangulate_image(tri, image_id)
    n_initial_points = recon.num_points3D()
    log.info(f"known poses: {len(gps)} rig frames placed from GPS + heading, {n_initial_points} points")

    # tighten from the initial tolerance down to COLMAP's 2° / 4 px
    start = cfg.known_pose_initial_angle_deg
    steps = np.geomspace(start, 2.0, max(cfg.known_pose_rounds, 2))
    rounds = [(float(a), float(max(4.0, 2 * a))) for a in steps]
    _refine(mapper, recon, cfg, rounds, "known poses")

    # frames without a heading (or without GPS): PnP against the triangulated points
    # frames without a heading (or without GPS): PnP against the triangulated points; a frame shares its
    # panorama's centre, so a PnP pose farther than known_pose_pnp_max_offset_m from it is wrong
    opts = _mapper_options(cfg, 4.0)
    tri = _tri_options(2.0, 4.0, cfg.seed)
    group_centre = _group_centres(recon, manifest, gps)
    groups = pano_groups(manifest)
    n_pnp = n_pnp_refused = 0
    refused: set[int] = set()
    for _ in range(3):
        added = 0
        for image_id in mapper.find_next_images(opts, False):
            if recon.images[image_id].has_pose or image_id in refused:
                continue
            if not mapper.register_next_image(opts, image_id):
                continue
            image = recon.images[image_id]
            centre = group_centre.get(groups.get(image.name, ""))
            offset = np.inf if centre is None else float(np.linalg.norm(image.projection_center() - centre))
            if offset > cfg.known_pose_pnp_max_offset_m:
                _drop_frame(recon, image.frame_id)
                refused.add(image_id)
                n_pnp_refused += 1
                continue
            mapper.triangulate_image(tri, image_id)
            added += 1
        n_pnp += added
        if not added:
            break
    # final rounds at COLMAP's tolerances: BA moves the poses a little more, retriangulation adds tracks
    _refine(mapper, recon, cfg, [(2.0, 4.0)] * 2, "known poses (final)")

    # duplicates of a registered frame take its pose
    n_dup = 0
    by_name = {im.name: im for im in recon.images.values()}
    for dup, primary in duplicate_primary(manifest).items():
        a, b = by_name.get(dup), by_name.get(primary)
        if a is None or b is None or a.has_pose or not b.has_pose:
            continue
        frame = recon.frames[a.frame_id]
        if len(_image_ids(frame)) != 1:
            continue
        frame.rig_from_world = b.cam_from_world()
        recon.register_frame(a.frame_id)
        mapper.triangulate_image(tri, a.image_id)
        n_dup += 1

    # rig frames that nothing but their GPS supports keep no pose
    n_unsupported = 0
    for frame_id in list(recon.reg_frame_ids()):
        if _frame_points(recon, frame_id) < cfg.known_pose_min_frame_points:
            _drop_frame(recon, frame_id)
            n_unsupported += 1
    final = _centre_spread(recon, gps)
    mapper.end_reconstruction(False)

    diag = {
        "rig_frames_from_gps": len(gps),
        "initial_points3D": n_initial_points,
        "frames_registered_by_pnp": n_pnp,
        "pnp_refused_off_panorama_centre": n_pnp_refused,
        "duplicates_given_primary_pose": n_dup,
        "frames_dropped_unsupported": n_unsupported,
        "rounds": [{"angle_deg": a, "reproj_px": r} for a, r in rounds],
        "centres_initial": initial,
        "centres_final": final,
    }
    return recon, diag
