"""Known-pose reconstruction of georeferenced panoramas: triangulate from GPS + heading, then refine.

Street View style frames come with a GPS position, a heading and a panorama id. Incremental mapping has to
discover every pose from the matches, and on weak inter-panorama matches (real photospheres: tens of verified
inliers per pair, watermarks) it falls apart into fragments or collapses. Here the poses are *given* and only
corrected:

1. every panorama is one rig frame (``rigs.write_pano_rigs``: sensors rotated as their sibling homographies
   say, ``pano_rotations.homography_rotations``, else by their heading differences as level cameras) whose
   initial pose is its GPS position (ENU metres about the scene origin, at an assumed camera height) and the
   rotation of its reference frame (from the homographies, else ``rigs.cam_from_enu_heading``);
2. the database's verified matches are triangulated with these poses held fixed, first with a loose angular
   tolerance (GPS is metres off);
3. bundle adjustment with the rig poses free, sensor-from-rig and the intrinsics (focal prior of the
   panorama self-calibration) fixed, Cauchy loss, and one GPS position prior per frame
   (``known_pose_gps_prior``: COLMAP's pose-prior bundle adjustment, σ ``priors.sigma_m`` /
   ``priors.sigma_up_m``; the priors fix the gauge, so scale and position do not drift); outlier points
   are filtered, tracks completed, merged and retriangulated with tightening thresholds,
   ``known_pose_rounds`` times;
4. frames without a heading (a heading range in the source) share their panorama's centre: where it is
   known, only their rotation is solved, from the 2D-3D correspondences with the centre fixed
   (``rotation_at_centre``: 3 unknowns, two-point RANSAC); elsewhere they are registered by PnP against
   the triangulated points (COLMAP's incremental registration continuing from this model); duplicates of a
   registered frame take its pose;
5. rig frames whose images end up with fewer than ``known_pose_min_frame_points`` observations keep no pose
   (nothing supports them beyond GPS).

With ``known_pose_guided_matching`` the posed pairs are then matched again along the epipolar lines of the
model's poses (``epipolar_rematch.guided_rematch``) and steps 1-5 run once more on those matches.

All poses are ``cam_from_world`` (OpenCV axes) in the scene's ENU frame (metres; held there by the GPS
priors); the align stage fits the GPS again and reports the residual. The diagnostics include the
spread of the panorama centres against their GPS positions (a collapsed model shows a small ratio).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap
from tqdm import tqdm

from histscene.build.epipolar_rematch import guided_rematch
from histscene.build.rigs import (
    cam_from_enu_heading,
    duplicate_primary,
    heading_in_range,
    heading_of,
    heading_ranges,
    pano_groups,
)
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


def group_gps_centres(manifest: pd.DataFrame, origin, height_m: float) -> tuple[dict, dict]:
    """(path -> panorama group, group -> (3,) mean GPS centre in ENU metres, ``height_m`` above the origin)."""
    groups = pano_groups(manifest)
    by_group: dict[str, list[np.ndarray]] = {}
    for path, row in manifest.set_index("path").iterrows():
        if np.isfinite(row["lat"]) and np.isfinite(row["lon"]):
            xyz = geodetic_to_enu(row["lat"], row["lon"], origin[2] + height_m, origin)
            by_group.setdefault(groups[path], []).append(np.asarray(xyz, float).reshape(3))
    return groups, {g: np.mean(v, axis=0) for g, v in by_group.items()}


def _initial_rig_poses(
    recon: pycolmap.Reconstruction,
    manifest: pd.DataFrame,
    origin,
    height_m: float,
    rotations: dict[str, np.ndarray] | None = None,
) -> dict[int, np.ndarray]:
    """frame_id -> (3,) ENU centre (metres) for every frame whose reference image has GPS and a heading.

    Sets the frame's ``rig_from_world`` (rig = its reference sensor: its rotation from ``rotations`` where
    given, else from its recorded heading, level) and registers it in ``recon``.
    """
    rotations = rotations or {}
    rows = manifest.set_index("path")
    groups, group_centre = group_gps_centres(manifest, origin, height_m)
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
        r = rotations[name] if name in rotations else cam_from_enu_heading(float(heading))
        frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(r), -r @ centre)
        recon.register_frame(frame_id)
        out[frame_id] = centre
    return out


def _ba_options(cfg: ReconstructConfig, *, refine_rotation: bool = True) -> pycolmap.BundleAdjustmentOptions:
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = cfg.known_poses.refine_focal
    ba.refine_principal_point = False
    ba.refine_extra_params = False
    ba.refine_sensor_from_rig = False
    ba.refine_rig_from_world = True
    ba.constant_rig_from_world_rotation = not refine_rotation
    ba.print_summary = False
    ba.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    ba.ceres.loss_function_scale = 2.0  # px: residuals beyond a few px are down-weighted
    ba.ceres.solver_options.max_num_iterations = 50
    ba.ceres.solver_options.num_threads = cfg.map_threads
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
    opts.filter_min_tri_angle = cfg.known_poses.min_tri_angle_deg
    opts.abs_pose_min_num_inliers = cfg.known_poses.pnp_min_inliers
    opts.abs_pose_min_inlier_ratio = 0.1
    opts.abs_pose_refine_focal_length = False
    opts.abs_pose_refine_extra_params = False
    opts.num_threads = cfg.map_threads
    opts.random_seed = cfg.seed
    return opts


def rotation_at_centre(
    bearings: np.ndarray,
    directions: np.ndarray,
    *,
    max_angle_rad: float,
    iterations: int,
    rng: np.random.Generator,
    allowed=None,
) -> tuple[np.ndarray | None, np.ndarray]:
    """The rotation ``R`` (cam_from_world) with ``bearings ≈ R @ directions`` when the camera centre is known.

    ``bearings`` (N, 3): unit rays of the image points in the camera (OpenCV axes); ``directions`` (N, 3):
    unit vectors from the known centre to their 3D points (world). Two-point RANSAC (a rotation is fixed by
    two non-parallel direction pairs) with inliers within ``max_angle_rad``, then the least-squares rotation
    of all inliers (Kabsch), and its inliers again. Three unknowns instead of PnP's six: a frame cut from a
    panorama whose centre is known needs far fewer correct matches. ``allowed`` (R -> bool, optional) drops
    hypotheses and results outside a prior (a heading range). Returns (R or None, inlier mask (N,)).
    """
    n = len(bearings)
    best = np.zeros(n, bool)
    if n < 2:
        return None, best

    def kabsch(b: np.ndarray, d: np.ndarray) -> np.ndarray:
        return umeyama(d, b, with_scale=False, centred=False).rotation

    cos_max = np.cos(max_angle_rad)
    for _ in range(iterations):
        i, j = rng.choice(n, 2, replace=False)
        if abs(float(directions[i] @ directions[j])) > 0.9999:
            continue
        r = kabsch(bearings[[i, j]], directions[[i, j]])
        if allowed is not None and not allowed(r):
            continue
        inl = np.einsum("ij,ij->i", bearings, directions @ r.T) >= cos_max
        if inl.sum() > best.sum():
            best = inl
    if best.sum() < 2:
        return None, best
    r = kabsch(bearings[best], directions[best])
    if allowed is not None and not allowed(r):
        return None, np.zeros(n, bool)
    inl = np.einsum("ij,ij->i", bearings, directions @ r.T) >= cos_max
    return r, inl


def _register_at_centre(
    recon: pycolmap.Reconstruction,
    graph: pycolmap.CorrespondenceGraph,
    image_id: int,
    centre: np.ndarray,
    cfg: ReconstructConfig,
    rng: np.random.Generator,
    heading_range: tuple[float, float] | None = None,
) -> int:
    """Register an image alone in its frame at a known centre from its 2D-3D correspondences.

    The correspondences are the image's matches to observations of triangulated points in registered images
    (one per image point). Accepted with ≥ ``known_pose_pnp_min_inliers`` inliers within 4 px; sets the
    frame's pose and registers it. With a ``heading_range`` from the source, rotations whose heading lies
    outside it (± ``known_pose_heading_margin_deg``) are refused. Returns the number of inliers (0: not
    registered).
    """
    image = recon.images[image_id]
    camera = recon.cameras[image.camera_id]
    xy, xyz = [], []
    for idx, p2d in enumerate(image.points2D):
        for corr in graph.extract_correspondences(image_id, idx):
            other = recon.images[corr.image_id] if recon.exists_image(corr.image_id) else None
            if other is None or not other.has_pose:
                continue
            point_id = other.points2D[corr.point2D_idx].point3D_id
            if recon.exists_point3D(point_id):
                xy.append(p2d.xy)
                xyz.append(recon.points3D[point_id].xyz)
                break
    if len(xy) < cfg.known_poses.pnp_min_inliers:
        return 0
    rays = np.asarray(camera.cam_from_img(np.asarray(xy, float)), float)
    bearings = np.c_[rays, np.ones(len(rays))]
    bearings /= np.linalg.norm(bearings, axis=1, keepdims=True)
    dirs = np.asarray(xyz, float) - centre
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)

    def allowed(r: np.ndarray) -> bool:
        return heading_in_range(heading_of(r), heading_range, cfg.known_poses.heading_margin_deg)

    r, inl = rotation_at_centre(
        bearings,
        dirs,
        max_angle_rad=4.0 / camera.mean_focal_length(),
        iterations=300,
        rng=rng,
        allowed=None if heading_range is None else allowed,
    )
    if r is None or int(inl.sum()) < cfg.known_poses.pnp_min_inliers:
        return 0
    frame = recon.frames[image.frame_id]
    frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(r), -r @ np.asarray(centre, float))
    recon.register_frame(image.frame_id)
    return int(inl.sum())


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


def _gps_by_image(recon: pycolmap.Reconstruction, manifest: pd.DataFrame, origin, height_m: float) -> dict:
    """image_id -> (3,) GPS centre (ENU metres, ``height_m`` above the origin) of the image's panorama group.

    All frames of a panorama share its mean GPS position; images without GPS are left out.
    """
    groups, centre = group_gps_centres(manifest, origin, height_m)
    return {
        image_id: centre[groups[image.name]]
        for image_id, image in recon.images.items()
        if image.name in groups and groups[image.name] in centre
    }


def _position_priors(recon: pycolmap.Reconstruction, gps_by_image: dict, cfg: ReconstructConfig) -> list:
    """One GPS position prior per registered frame (on its reference image, else its first image).

    A panorama's GPS is one measurement: its rig frame gets one prior, not one per sensor. Covariance
    diag(``priors.sigma_m``², ``priors.sigma_m``², ``priors.sigma_up_m``²) in ENU metres.
    """
    cov = np.diag([cfg.priors.sigma_m**2, cfg.priors.sigma_m**2, cfg.priors.sigma_up_m**2])
    priors = []
    for frame_id in recon.reg_frame_ids():
        frame = recon.frames[frame_id]
        ids = [i for i in _image_ids(frame) if i in gps_by_image]
        if not ids:
            continue
        ref = [i for i in ids if recon.images[i].camera_id == frame.rig.ref_sensor_id.id]
        image = recon.images[(ref or ids)[0]]
        prior = pycolmap.PosePrior()
        prior.corr_data_id = image.data_id
        prior.position = np.asarray(gps_by_image[image.image_id], float).reshape(3, 1)
        prior.position_covariance = cov
        prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
        priors.append(prior)
    return priors


def _adjust_bundle(mapper, recon, cfg: ReconstructConfig, opts, gps_by_image: dict | None) -> None:
    """Global bundle adjustment; with ``gps_by_image`` the GPS position priors fix the gauge (metric, ENU).

    Without priors: the mapper's own global bundle adjustment (gauge fixed by two frames: scale and
    position drift with the weak matches).
    """
    ba = _ba_options(cfg, refine_rotation=cfg.known_poses.refine_rotation)
    if gps_by_image is None:
        mapper.adjust_global_bundle(opts, ba)
        return
    mapper.observation_manager.filter_observations_with_negative_depth()
    config = pycolmap.BundleAdjustmentConfig()
    for frame_id in recon.reg_frame_ids():
        for image_id in _image_ids(recon.frames[frame_id]):
            config.add_image(image_id)
    prior_opts = pycolmap.PosePriorBundleAdjustmentOptions()
    # GPS outliers (a few metres is normal, tens happen) must not bend the model: robust loss on the
    # covariance-weighted residual, scale = the 95 % radius of a 3-D Gaussian (in sigmas)
    prior_opts.ceres.prior_position_loss_function_type = pycolmap.LossFunctionType.CAUCHY
    prior_opts.alignment_ransac.random_seed = cfg.seed
    priors = _position_priors(recon, gps_by_image, cfg)
    adjuster = pycolmap.create_pose_prior_bundle_adjuster(ba, prior_opts, config, priors, recon)
    adjuster.solve()


def _refine(
    mapper, recon, cfg: ReconstructConfig, rounds: list[tuple[float, float]], log_tag: str, gps_by_image
) -> None:
    """Rounds of (bundle adjustment, filtering, track completion/merging, retriangulation)."""
    for angle, reproj in rounds:
        tri = _tri_options(angle, reproj, cfg.seed)
        opts = _mapper_options(cfg, reproj)
        n_filtered = mapper.filter_points(opts)  # first drop what the current poses cannot explain
        _adjust_bundle(mapper, recon, cfg, opts, gps_by_image)
        n_filtered += mapper.filter_points(opts)
        n_merged = mapper.complete_and_merge_tracks(tri)
        n_re = mapper.retriangulate(tri)
        log.info(
            f"{log_tag}: BA at {angle}°/{reproj} px: filtered {n_filtered}, completed/merged {n_merged}, "
            f"retriangulated {n_re}; {recon.num_points3D()} points"
        )


def reconstruct_known_poses(
    database: Path,
    manifest: pd.DataFrame,
    origin: tuple[float, float, float],
    cfg: ReconstructConfig,
    *,
    rotations: dict[str, np.ndarray] | None = None,
) -> tuple[pycolmap.Reconstruction, dict]:
    """Known-pose reconstruction (module docstring) from a matched database whose rigs/frames are written.

    ``manifest``: the contemporary manifest (paths = database image names; ``lat``, ``lon``, ``compass_deg``,
    ``extra.pano_id``, ``sha256``); ``origin``: scene origin (lat °, lon °, alt m). Returns the model (poses
    ``cam_from_world``, frame ≈ ENU metres) and diagnostics. With ``known_pose_guided_matching`` the posed
    pairs are re-matched under the first model's poses (``guided_rematch``, rewriting their two-view
    geometries in ``database``) and the mapping runs again from them (diagnostics ``guided_matching`` and
    ``first_pass``). ``rotations``: cam_from_enu of frames known better than from their recorded heading (a rig
    frame starts at its reference frame's; ``reconstruct.homography_rotations``).
    """
    recon, diag = _mapping_pass(database, manifest, origin, cfg, rotations)
    if not cfg.known_poses.guided_matching:
        return recon, diag
    t0 = time.perf_counter()
    guided = guided_rematch(database, recon, cfg)
    guided["seconds"] = round(time.perf_counter() - t0, 2)
    first = {"registered_images": recon.num_reg_images(), "points3D": recon.num_points3D()}
    log.info(f"known poses: guided matching under the first model's poses: {guided}")
    recon, diag = _mapping_pass(database, manifest, origin, cfg, rotations)
    return recon, {**diag, "guided_matching": guided, "first_pass": first}


def _mapping_pass(
    database: Path,
    manifest: pd.DataFrame,
    origin: tuple[float, float, float],
    cfg: ReconstructConfig,
    rotations: dict[str, np.ndarray] | None = None,
) -> tuple[pycolmap.Reconstruction, dict]:
    """One known-pose mapping pass over the database's current two-view geometries."""
    db = pycolmap.Database.open(database)
    try:
        cache_opts = pycolmap.DatabaseCacheOptions()
        cache_opts.min_num_matches = cfg.known_poses.min_matches
        cache_opts.ignore_watermarks = True  # "Google"/author credits in the corners match across panoramas
        cache = pycolmap.DatabaseCache.create(db, cache_opts)
    finally:
        db.close()
    mapper = pycolmap.IncrementalMapper(cache)
    recon = pycolmap.Reconstruction()
    mapper.begin_reconstruction(recon)
    gps = _initial_rig_poses(recon, manifest, origin, cfg.known_poses.height_m, rotations)
    if len(gps) < 2:
        raise ValueError(
            f"{database}: known-pose mapping needs ≥ 2 frames with GPS and heading, found {len(gps)} "
            "(manifest columns lat, lon, compass_deg)"
        )
    initial = _centre_spread(recon, gps)

    tri = _tri_options(cfg.known_poses.initial_angle_deg, cfg.known_poses.initial_angle_deg * 2, cfg.seed)
    for image_id in tqdm(sorted(recon.reg_image_ids()), desc="triangulate (known poses)", leave=False):
        mapper.triangulate_image(tri, image_id)
    n_initial_points = recon.num_points3D()
    log.info(f"known poses: {len(gps)} rig frames placed from GPS + heading, {n_initial_points} points")

    # tighten from the initial tolerance down to COLMAP's 2° / 4 px
    start = cfg.known_poses.initial_angle_deg
    steps = np.geomspace(start, 2.0, max(cfg.known_poses.rounds, 2))
    rounds = [(float(a), float(max(4.0, 2 * a))) for a in steps]
    gps_by_image = (
        _gps_by_image(recon, manifest, origin, cfg.known_poses.height_m) if cfg.known_poses.gps_prior else None
    )
    _refine(mapper, recon, cfg, rounds, "known poses", gps_by_image)

    # frames without a heading (or without GPS). A frame shares its panorama's centre, so where that centre
    # is known (known_pose_centre_rotation) only its rotation is solved ("rotation_at_centre"); else PnP
    # against the triangulated points, refused farther than known_pose_pnp_max_offset_m from the centre
    opts = _mapper_options(cfg, 4.0)
    tri = _tri_options(2.0, 4.0, cfg.seed)
    group_centre = _group_centres(recon, manifest, gps)
    groups = pano_groups(manifest)
    graph = cache.correspondence_graph
    rng = np.random.default_rng(cfg.seed)
    ranges = heading_ranges(manifest)
    n_pnp = n_pnp_refused = n_rot = n_off_range = 0
    refused: set[int] = set()
    for _ in range(3):
        added = 0
        for image_id in mapper.find_next_images(opts, False):
            if recon.images[image_id].has_pose or image_id in refused:
                continue
            image = recon.images[image_id]
            centre = group_centre.get(groups.get(image.name, ""))
            heading_range = ranges.get(image.name)
            alone = len(_image_ids(recon.frames[image.frame_id])) == 1  # rig frames' sensors move together: PnP
            if cfg.known_poses.centre_rotation and centre is not None and alone:
                if _register_at_centre(recon, graph, image_id, centre, cfg, rng, heading_range):
                    mapper.triangulate_image(tri, image_id)
                    added += 1
                    n_rot += 1
                continue  # too few correspondences even for its rotation: PnP (6 unknowns) would not do better
            if not mapper.register_next_image(opts, image_id):
                continue
            offset = np.inf if centre is None else float(np.linalg.norm(image.projection_center() - centre))
            off_range = heading_range is not None and not heading_in_range(
                heading_of(image.cam_from_world().rotation.matrix()), heading_range, cfg.known_poses.heading_margin_deg
            )
            if offset > cfg.known_poses.pnp_max_offset_m or off_range:
                _drop_frame(recon, image.frame_id)
                refused.add(image_id)
                n_pnp_refused += int(offset > cfg.known_poses.pnp_max_offset_m)
                n_off_range += int(off_range)
                continue
            mapper.triangulate_image(tri, image_id)
            added += 1
            n_pnp += 1
        if not added:
            break
    # final rounds at COLMAP's tolerances: BA moves the poses a little more, retriangulation adds tracks
    _refine(mapper, recon, cfg, [(2.0, 4.0)] * 2, "known poses (final)", gps_by_image)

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
        if _frame_points(recon, frame_id) < cfg.known_poses.min_frame_points:
            _drop_frame(recon, frame_id)
            n_unsupported += 1
    final = _centre_spread(recon, gps)
    mapper.end_reconstruction(False)

    diag = {
        "rig_frames_from_gps": len(gps),
        "initial_points3D": n_initial_points,
        "frames_registered_by_pnp": n_pnp,
        "frames_registered_at_panorama_centre": n_rot,
        "pnp_refused_off_heading_range": n_off_range,
        "pnp_refused_off_panorama_centre": n_pnp_refused,
        "duplicates_given_primary_pose": n_dup,
        "frames_dropped_unsupported": n_unsupported,
        "rounds": [{"angle_deg": a, "reproj_px": r} for a, r in rounds],
        "centres_initial": initial,
        "centres_final": final,
    }
    return recon, diag
