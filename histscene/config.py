"""Scene configs: kw-only dataclasses loaded from TOML, and the built-in scene registry.

A scene config names a scene, its geodetic origin and area, its image sources and the build options.
The format is documented in docs/CONFIG.md; every field below carries its default and why.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar

from histscene.errors import HistsceneError
from histscene.neural.config import PRESETS as NEURAL_PRESETS


class ConfigError(HistsceneError):
    """A scene config that cannot be used; the message names the file and the key."""


def check_choices(cls, values: dict, where: str) -> None:
    """ConfigError naming ``where`` and the key when a mode string in ``values`` is not one of ``cls.CHOICES``."""
    for key, choices in getattr(cls, "CHOICES", {}).items():
        if key in values and values[key] not in choices:
            raise ConfigError(f"{where}.{key} {values[key]!r} must be one of {', '.join(choices)}")


def check_ranges(cls, values: dict, where: str) -> None:
    """ConfigError naming ``where`` and the key when a number in ``values`` lies outside ``cls.RANGES``.

    ``RANGES`` maps a field to (low, high, low_open): the value must be finite, ≥ low (> low when low_open)
    and ≤ high (None: no bound).
    """
    for key, (low, high, low_open) in getattr(cls, "RANGES", {}).items():
        if key not in values:
            continue
        v = values[key]
        try:
            finite = math.isfinite(v)
        except OverflowError:  # an integer too large for a float
            finite = False
        bad = not finite or (v <= low if low_open else v < low) or (high is not None and v > high)
        if bad:
            rel = ">" if low_open else "≥"
            span = f"{rel} {low:g}" + (f" and ≤ {high:g}" if high is not None else "")
            raise ConfigError(f"{where}.{key} {v!r} must be a finite number {span}")


@dataclass(kw_only=True)
class Origin:
    lat: float  # WGS84 latitude of the ENU origin, degrees
    lon: float  # WGS84 longitude of the ENU origin, degrees
    alt: float = 0.0  # ellipsoidal height of the origin, metres


@dataclass(kw_only=True)
class Area:
    """The area of interest around the origin: a radius, or an explicit lon/lat bounding box."""

    radius_m: float | None = 150.0  # metres around the origin
    bbox: list[float] | None = None  # [min_lon, min_lat, max_lon, max_lat], degrees (overrides radius)


@dataclass(kw_only=True)
class SourceConfig:
    kind: str  # a key of histscene.sources.SOURCES: demo, local, mapillary, europeana, commons
    role: str = "both"  # contemporary, historic, or both (the demo and local sources provide both)
    options: dict[str, Any] = field(default_factory=dict)  # source-specific, parsed by the source


@dataclass(kw_only=True)
class KnownPosesConfig:
    """``[build.reconstruct.known_poses]``: the known-pose mapper (GPS + heading poses refined; known_poses.py)."""

    height_m: float = 2.5  # camera height above the origin, m (car / tripod)
    initial_angle_deg: float = 8.0  # first triangulation's angular tolerance, degrees (GPS is metres off)
    rounds: int = 8  # bundle adjustment + filter + retriangulate rounds (tolerance down to 2° / 4 px)
    min_tri_angle_deg: float = 1.5  # points seen under a smaller triangulation angle are dropped, degrees
    min_matches: int = 12  # verified inliers for a pair to count
    pnp_min_inliers: int = 15  # PnP inliers for a frame without heading
    pnp_max_offset_m: float = 3.0  # a PnP-registered frame must lie this close to its panorama's centre, m
    centre_rotation: bool = True  # a heading-less frame at its panorama's known centre: solve its rotation only
    heading_margin_deg: float = 10.0  # a frame with a heading range must face within it ± this, degrees
    max_heading_drift_deg: float = 15.0  # p90 of |model heading - recorded heading| above this: flagged, degrees
    min_frame_points: int = 15  # observations a rig frame needs to keep its pose
    refine_focal: bool = False  # refine the focal length (False: fixed at the panorama self-calibration)
    refine_rotation: bool = True  # refine rig rotations (False: held where the rigs start them)
    gps_prior: bool = True  # GPS position priors (build.reconstruct.priors.sigma_m, sigma_up_m) fix the BA gauge
    guided_matching: bool = True  # re-match posed pairs along their epipolar lines, then map again
    guided_band_px: float = 4.0  # guided matching: max distance to the pose's epipolar line, px
    guided_ratio: float = 0.8  # guided matching: best vs second-best candidate on the band (Lowe ratio)
    guided_max_distance: float = 0.7  # guided matching: cap on the unit-descriptor L2 distance (SIFT)


@dataclass(kw_only=True)
class ReconstructLearnedConfig:
    """``[build.reconstruct.learned]``: learned contemporary matching (``features = "aliked-lightglue"``); the
    features themselves are set in ``[build.register.learned]``."""

    pair_max_distance_m: float = 40.0  # frames of panoramas this close (GPS, m) whose views overlap are paired
    min_pair_inliers: int = 15  # a pair is kept with this many fundamental-matrix inliers


@dataclass(kw_only=True)
class PanoConfig:
    """``[build.reconstruct.pano]``: panoramas (frames sharing a pano id): stitch-aware pairing, focal priors and
    camera rigs (histscene/build/rigs.py)."""

    neighbours: int = 6  # pano pairing: nearest other panoramas whose frames are all paired
    match_max_ratio: float = 0.8  # SIFT ratio test with pano pairing
    focal_from_panoramas: bool = True  # pano pairing: focal prior from pure-rotation homographies in a panorama
    rigs: bool = True  # pano pairing: each panorama a camera rig (one centre; frame rotations as below)
    estimate_missing_headings: bool = False  # rigs: headings of frames without one, from homographies
    rotations_from_best_sibling: bool = True  # rigs: heading-less frames placed by their best sibling's homography
    rotations_from_homographies: bool = True  # rigs: every frame's rotation from all its sibling homographies
    sibling_min_inliers: int = 100  # homography inliers (3 px) a sibling pair needs for the two options above


@dataclass(kw_only=True)
class PriorsConfig:
    """``[build.reconstruct.priors]``: GPS positions as position priors (incremental mapper and known-pose BA)."""

    enabled: bool = False  # GPS positions as incremental-mapper position priors (use_prior_position)
    sigma_m: float = 5.0  # one-sigma horizontal GPS error of a position prior, m
    sigma_up_m: float = 10.0  # one-sigma vertical error of a position prior, m (height is assumed)
    height_m: float = 2.5  # assumed camera height above the origin for priors, m


@dataclass(kw_only=True)
class SpatialConfig:
    """``[build.reconstruct.spatial]``: GPS neighbourhoods of spatial, sequential and pano pairing."""

    neighbours: int = 20  # GPS neighbours per image for spatial pairing (frames before and after, sequential)
    max_distance_m: float = 80.0  # never pair images whose GPS positions are farther apart, m (spatial, pano)


PAIRINGS = ("auto", "exhaustive", "spatial", "sequential", "pano")  # build.reconstruct.pairing
MAPPERS = ("auto", "incremental", "known_poses")  # build.reconstruct.mapper
MAPPER_PRESETS = ("auto", "default", "rig")  # build.reconstruct.mapper_preset
RECONSTRUCT_FEATURES = ("auto", "sift", "aliked-lightglue")  # build.reconstruct.features


@dataclass(kw_only=True)
class ReconstructConfig:
    max_image_size: int = 1024  # long side for SIFT extraction, px
    max_num_features: int = 4096  # SIFT features per image
    pairing: str = "auto"  # auto | exhaustive | spatial | sequential | pano (stitch-aware, histscene/build/rigs.py)
    match_max_ratio: float = 0.8  # SIFT ratio test of contemporary matching (COLMAP's default)
    mapper_preset: str = "auto"  # auto | default | rig (reconstruct.MAPPER_PRESETS; auto: rig when rigs are used)
    exhaustive_max_images: int = 40  # 'auto' pairs exhaustively up to this many images (n²/2 pairs)
    num_threads: int = -1  # SIFT extraction and matching threads (-1: all cores); results do not depend on it
    map_threads: int = 1  # mapping + bundle adjustment threads; more is faster, but runs then differ slightly
    seed: int = 0  # COLMAP random seed (mapping, and the matches' geometric verification)
    camera_model: str = "SIMPLE_RADIAL"  # COLMAP camera model of the contemporary images (one per image)
    mapper: str = "auto"  # auto | incremental | known_poses (auto: known_poses with pano ids + headings)
    reuse_matches: bool = False  # keep a matched sfm/database.db of the same images (skip extraction/matching)
    features: str = "auto"  # auto (learned for known-pose scenes, with the weights) | sift | aliked-lightglue
    pano: PanoConfig = field(default_factory=PanoConfig)
    priors: PriorsConfig = field(default_factory=PriorsConfig)
    spatial: SpatialConfig = field(default_factory=SpatialConfig)
    known_poses: KnownPosesConfig = field(default_factory=KnownPosesConfig)
    learned: ReconstructLearnedConfig = field(default_factory=ReconstructLearnedConfig)

    CHOICES: ClassVar[dict] = {
        "pairing": PAIRINGS, "mapper": MAPPERS, "mapper_preset": MAPPER_PRESETS, "features": RECONSTRUCT_FEATURES,
    }  # fmt: skip
    RENAMED: ClassVar[dict] = {
        **{f"known_pose_{f}": f"known_poses.{f}" for f in KnownPosesConfig.__dataclass_fields__},
        **{f"learned_{f}": f"learned.{f}" for f in ReconstructLearnedConfig.__dataclass_fields__},
        "pano_neighbours": "pano.neighbours", "pano_match_max_ratio": "pano.match_max_ratio", "pano_rigs": "pano.rigs",
        **{f: f"pano.{f}" for f in ("focal_from_panoramas", "estimate_missing_headings", "rotations_from_best_sibling",
                                    "rotations_from_homographies", "sibling_min_inliers")},
        "pose_priors": "priors.enabled", "prior_sigma_m": "priors.sigma_m", "prior_sigma_up_m": "priors.sigma_up_m",
        "prior_height_m": "priors.height_m",
        "spatial_neighbours": "spatial.neighbours", "spatial_max_distance_m": "spatial.max_distance_m",
    }  # fmt: skip

    def __post_init__(self) -> None:
        check_choices(type(self), vars(self), "build.reconstruct")


@dataclass(kw_only=True)
class AlignConfig:
    ransac_threshold_m: float = 8.0  # ~3 sigma of street-level GPS noise (a few metres per axis)
    max_median_residual_m: float = 5.0  # quality gate: median GPS residual after alignment
    min_inliers: int = 5  # quality gate: GPS positions consistent with the Sim3
    use_altitude: bool = False  # GPS altitude is too noisy for most sources; fit on a 2-D-weighted gravity
    camera_height_m: float = 1.6  # assumed height above ground for street-level images without altitude


@dataclass(kw_only=True)
class LearnedConfig:
    """``[build.register.learned]``: ALIKED + LightGlue features (``features`` with ``aliked-lightglue``)."""

    weights_dir: str = ""  # folder of the two checkpoints; empty: $HISTSCENE_LIGHTGLUE_WEIGHTS, else torch hub
    device: str = "auto"  # auto (CUDA when available) | cpu | cuda
    max_keypoints: int = 2048  # ALIKED keypoints per image
    max_side: int = 1024  # long side images are downscaled to for ALIKED, px
    top_k: int = 10  # contemporary frames matched by LightGlue per photo (most mutual nearest neighbours)
    min_pair_inliers: int = 25  # a frame counts with this many fundamental-matrix inliers
    min_angle_deg: float = 1.5  # triangulation: smallest angle between the two widest rays, degrees
    covisible_after: int = 3  # triangulation: after this many verified frames (or the retrieved ones) ...
    covisible_frames: int = 3  # ... also match each one's best covisible model frames at other positions
    max_rmse_px: float = 4.0  # acceptance rule's RMSE bound with learned features, px (replaces acceptance's)

    CHOICES: ClassVar[dict] = {"device": ("auto", "cpu", "cuda")}

    def __post_init__(self) -> None:
        check_choices(type(self), vars(self), "build.register.learned")


@dataclass(kw_only=True)
class GuidedConfig:
    """``[build.register.guided]``: guided matching around a PnP pose (projected model points)."""

    rounds: int = 2  # rounds of guided matching (0: off); a round stays only if it adds PnP inliers
    radius_px: float = 4.0  # search radius around each projected model point, px
    ratio: float = 0.9  # best vs second-best candidate point (Lowe ratio)
    max_distance: float = 200.0  # descriptor L2 cap (uint8 RootSIFT, norm 512)
    min_inliers: int = 12  # guided matching starts from a PnP pose with at least this many inliers


@dataclass(kw_only=True)
class PropagationConfig:
    """``[build.register.propagation]``: joint registration through registered historic photos."""

    enabled: bool = False  # register photos left over through registered historic photos
    rounds: int = 2  # a photo registered through others can anchor more in the next round
    anchor_max_centre_std_m: float = 0.5  # an anchor's camera-centre standard deviation at most, m
    anchor_max_rotation_std_deg: float = 0.5  # an anchor's rotation standard deviation at most, degrees
    min_direct_inliers: int = 12  # own direct 2-D/3-D matches that must agree with a propagated pose


@dataclass(kw_only=True)
class JointConfig:
    """``[build.register.joint]``: the archival photos reconstructed together, attached in one adjustment."""

    enabled: bool = True  # reconstruct the historic photos among themselves and attach the sub-model(s)
    pairs_per_photo: int = 8  # photos each is matched with (most descriptor votes; 0: every pair)
    min_pair_inliers: int = 20  # a historic pair counts with this many fundamental-matrix inliers
    min_pair_inlier_ratio: float = 0.35  # ... and this share of its ratio-test matches
    guided_inliers: bool = False  # cross-temporal: also the per-photo pose's PnP inliers after guided matching
    min_model_photos: int = 2  # photos a sub-model needs to be attached
    mapper_init_min_inliers: int = 100  # COLMAP mapper: verified matches of a sub-model's first pair, at least
    mapper_init_min_angle_deg: float = 16.0  # COLMAP mapper: median triangulation angle of that pair, degrees
    similarity_max_error_m: float = 2.0  # RANSAC inlier bound of the sub-model -> model similarity, model units (m)
    min_similarity_inliers: int = 12  # cross-temporal 3-D pairs that must agree with the similarity, at least
    min_cross_inliers: int = 30  # cross-temporal observations of the sub-model agreeing after the adjustment
    max_cross_rmse_px: float = 3.0  # RMSE of those observations, px at the features' scale, at most
    min_photo_agreeing: int = 8  # a photo's own direct matches within max_error_px of its joint pose, at least
    loss_px: float = 2.0  # Huber scale of the joint adjustment's reprojection residuals, px
    combine: str = "fill"  # fill (joint poses for photos not registered alone) | fill+better (+ where σ is smaller)
    bootstrap_samples: int = 16  # re-adjustments on resampled cross-temporal observations (calibrated σ; < 2: raw σ)
    bridges: bool = False  # learned path: photos SIFT registered alone take part too (historic matches only)
    sift_path: bool = False  # also run where the register stage runs SIFT alone (demo: no photo added, minutes)
    centre_inflation: float = 1.4  # joint σ: × [build.register.uncertainty]'s centre inflation (demo fit)
    rotation_inflation: float = 1.9  # joint σ: × its rotation inflation (demo fit, docs/REGISTRATION.md §2.2)

    CHOICES: ClassVar[dict] = {"combine": ("fill", "fill+better")}
    RANGES: ClassVar[dict] = {"centre_inflation": (0.0, 100.0, True), "rotation_inflation": (0.0, 100.0, True)}

    def __post_init__(self) -> None:
        check_choices(type(self), vars(self), "build.register.joint")
        check_ranges(type(self), vars(self), "build.register.joint")


@dataclass(kw_only=True)
class AcceptanceConfig:
    """``[build.register.acceptance]``: the rule a PnP pose must pass to count as registered, and its tier.

    The σ bounds apply to the calibrated σ within the model (``[build.register.uncertainty]``,
    docs/REGISTRATION.md): a pose
    within the exact bounds is tier ``exact``; one that passes every other rule but only the coarse bounds is
    tier ``coarse``; beyond those it is refused.
    """

    min_inliers: int = 30  # PnP inliers among the direct correspondences, at least
    min_inlier_ratio: float = 0.2  # inliers / direct 2-D/3-D correspondences, at least
    max_rmse_px: float = 3.0  # inliers' reprojection RMSE, px of the image the features were detected in
    min_focal_ratio: float = 0.3  # focal length / long image side, at least
    max_focal_ratio: float = 10.0  # focal length / long image side, at most
    max_centre_std_m: float = 1.0  # tier exact: calibrated camera-centre σ at most, m (metric scenes)
    max_rotation_std_deg: float = 1.0  # tier exact: calibrated rotation σ at most, degrees
    coarse_max_centre_std_m: float = 3.0  # tier coarse: calibrated camera-centre σ at most, m (metric scenes)
    coarse_max_rotation_std_deg: float = 3.0  # tier coarse: calibrated rotation σ at most, degrees
    min_depth_spread: float = 0.05  # (p90 - p10) / median inlier depth, at least (below: focal ~ distance)
    coarse_min_depth_spread: float = 0.0  # tier coarse also needs this depth spread (below: exact bounds only)
    learned_coarse_min_depth_spread: float = 0.1  # the same for learned-feature poses (register.learned_rule)
    max_height_m: float = 120.0  # camera height above the scene's ground (ENU z), m, at most (metric scenes)
    min_height_m: float = -5.0  # camera height above the scene's ground, m, at least (metric scenes)
    max_elevation_deg: float = 60.0  # optical axis above the horizon, degrees, at most (metric scenes)

    RANGES: ClassVar[dict] = {
        "max_centre_std_m": (0.0, None, True),
        "max_rotation_std_deg": (0.0, None, True),
        "coarse_max_centre_std_m": (0.0, None, True),
        "coarse_max_rotation_std_deg": (0.0, None, True),
        "coarse_min_depth_spread": (0.0, None, False),
        "learned_coarse_min_depth_spread": (0.0, None, False),
    }

    def __post_init__(self) -> None:
        self.check_values(vars(self), "build.register.acceptance")

    @classmethod
    def check_values(cls, values: dict, where: str) -> None:
        """ConfigError naming ``where`` when a coarse bound is tighter than the exact one."""
        for exact in ("max_centre_std_m", "max_rotation_std_deg"):
            coarse = f"coarse_{exact}"
            lo = values.get(exact, cls.__dataclass_fields__[exact].default)
            hi = values.get(coarse, cls.__dataclass_fields__[coarse].default)
            if hi < lo:
                raise ConfigError(
                    f"{where}.{coarse} {hi!r} must be ≥ {exact} {lo!r} "
                    "(the coarse tier holds what the exact one does not)"
                )


@dataclass(kw_only=True)
class UncertaintyConfig:
    """``[build.register.uncertainty]``: the calibrated σ of a registered pose (histscene/build/uncertainty.py)."""

    bootstrap_samples: int = 32  # re-solves of the pose on inliers resampled with replacement (< 2: none)
    seed: int = 0  # seed of the resampling (sample b's PnP-RANSAC: seed + b)
    alignment: bool = True  # add the spread of the GPS alignment (alignment.json -> bootstrap), metric scenes
    centre_inflation: float = 1.5  # calibrated centre σ = this × the combined spread (demo fit, REGISTRATION.md)
    rotation_inflation: float = 1.25  # calibrated rotation σ = this × the combined spread (demo fit, REGISTRATION.md)

    RANGES: ClassVar[dict] = {
        "bootstrap_samples": (0, 10000, False),
        "centre_inflation": (0.0, 100.0, True),
        "rotation_inflation": (0.0, 100.0, True),
    }


PREPROCESS_MODES = ("none", "clahe", "gamma", "gamma+clahe")  # build.register.preprocess
MATCHING_MODES = ("global", "retrieval")  # build.register.matching
REGISTER_FEATURES = ("auto", "sift", "aliked-lightglue", "sift+aliked-lightglue")  # build.register.features


@dataclass(kw_only=True)
class RegisterConfig:
    preprocess: str = "clahe"  # none | clahe | gamma | gamma+clahe: tone normalisation for grey, faded scans
    matching: str = "global"  # global (one index of all observations) | retrieval (top-k frames, pairwise)
    retrieval_top_k: int = 12  # retrieval: contemporary frames matched pairwise per historic photo
    verify_max_error_px: float = 4.0  # fundamental-matrix RANSAC threshold per pair, px
    min_pair_inliers: int = 20  # retrieval/propagation: a pair counts only with this many verified matches
    min_pair_inlier_ratio: float = 0.35  # ... and this share of its ratio-test matches
    border_frac: float = 0.0  # drop features this close to the edges (× image size): mounts, captions
    upright: bool = False  # SIFT without orientation for the historic photos
    domain_size_pooling: bool = False  # DSP-SIFT descriptors for the historic photos
    estimate_affine_shape: bool = False  # affine-adapted SIFT for the historic photos
    clahe_clip: float = 3.0  # CLAHE clip limit (OpenCV units)
    max_image_size: int = 1600  # long side for the historic photos' SIFT, px
    max_num_features: int = 8192  # SIFT features per historic photo
    ratio_test: float = 0.85  # Lowe ratio of the historic photos' matches (then geometric verification)
    max_error_px: float = 8.0  # PnP-RANSAC inlier threshold, px (at full resolution)
    refine_principal_point: bool = True  # refine f, cx, cy with the pose (archival prints are cropped; refine.py)
    pp_prior_frac: float = 0.05  # one-sigma prior of the principal point around the centre, × image size
    naive: bool = False  # the plain pipeline: no preprocessing, default SIFT, matches only to few images
    feature_workers: int = 2  # processes extracting historic SIFT ahead of matching (1: none)
    features: str = "auto"  # auto (sift+aliked-lightglue with weights, else sift) | sift | aliked-lightglue | sift+...
    guided: GuidedConfig = field(default_factory=GuidedConfig)
    propagation: PropagationConfig = field(default_factory=PropagationConfig)
    joint: JointConfig = field(default_factory=JointConfig)
    acceptance: AcceptanceConfig = field(default_factory=AcceptanceConfig)
    uncertainty: UncertaintyConfig = field(default_factory=UncertaintyConfig)
    learned: LearnedConfig = field(default_factory=LearnedConfig)

    CHOICES: ClassVar[dict] = {
        "preprocess": PREPROCESS_MODES,
        "matching": MATCHING_MODES,
        "features": REGISTER_FEATURES,
    }
    RENAMED: ClassVar[dict] = {
        **{f"learned_{f}": f"learned.{f}" for f in LearnedConfig.__dataclass_fields__},
        **{f"guided_{f}": f"guided.{f}" for f in GuidedConfig.__dataclass_fields__},
        "propagate": "propagation.enabled",
        "propagation_rounds": "propagation.rounds",
        "anchor_max_centre_std_m": "propagation.anchor_max_centre_std_m",
        "anchor_max_rotation_std_deg": "propagation.anchor_max_rotation_std_deg",
        "min_direct_inliers_propagated": "propagation.min_direct_inliers",
        **{f: f"acceptance.{f}" for f in AcceptanceConfig.__dataclass_fields__},
    }

    def __post_init__(self) -> None:
        check_choices(type(self), vars(self), "build.register")


@dataclass(kw_only=True)
class FilterConfig:
    alpha: float = 1.5  # paper Sec. 3.2: keep if nearest-historic distance <= alpha * max historic pairwise
    embedder: str = "clip"  # a key of histscene.features.EMBEDDERS; falls back offline with a warning
    # per embedder name, keyword arguments of its class, e.g. {clip = {model_name = "ViT-B-32",
    # pretrained = "openai", checkpoint = "/path/to/weights.bin"}}; empty: the classes' own defaults
    options: dict[str, dict[str, Any]] = field(default_factory=dict)


@dataclass(kw_only=True)
class NeuralConfig:
    preset: str = "cpu"  # tiny | cpu | full: a key of histscene.neural.config.PRESETS (docs/NEURAL.md)

    CHOICES: ClassVar[dict] = {"preset": tuple(NEURAL_PRESETS)}

    def __post_init__(self) -> None:
        check_choices(type(self), vars(self), "build.neural")


@dataclass(kw_only=True)
class DiagnosticsConfig:
    """``[build.validate.diagnostics]``: how a photo is compared with the render at its pose."""

    work_long_side: int = 480  # px: images are compared at this size (speed; Table 3 needs structure, not detail)
    blur_sigma_px: float = 1.0  # Gaussian pre-smoothing for gradients (px at work size): sparse renders are noisy
    canny_sigma: float = 2.0  # skimage Canny sigma (px at work size)
    canny_low_quantile: float = 0.80  # quantile thresholds: contrast-independent (historic scans vary a lot)
    canny_high_quantile: float = 0.90
    edge_tolerance_frac: float = 0.005  # edge match tolerance as a fraction of the image diagonal (3 px at 480x360)
    edge_tolerance_min_px: float = 1.5  # never stricter than this (px)
    min_coverage: float = 0.02  # share of the image the render must cover, else the image scores are NaN
    render_smooth_sigma_px: float = 2.0  # blur of the render grey, px at work size: hides splat boundaries


@dataclass(kw_only=True)
class PrescreenConfig:
    """``[build.validate.prescreen]``: the automatic accept / reject proposals (a person's decision wins)."""

    min_points_in_view: int = 30  # fewer sparse points than this cannot support a pose check
    min_render_coverage: float = 0.05  # share of the image the render must cover to compare anything
    min_edge_f1: float = 0.275  # edge F1 of photo vs render, at least (fitted: docs/VALIDATION.md)
    min_grad_ncc: float = 0.05  # gradient NCC of photo vs render, at least (fitted: docs/VALIDATION.md)
    max_reproj_error_px: float = 4.0  # when tracks exist: mean error of observed points (PnP gate is 8 px)


# build.validate.renderer: "auto" or a key of histscene.render.RENDERERS (a test keeps the two in step; that
# registry imports the layout, which imports this module)
RENDERER_CHOICES = ("auto", "sparse", "neural")
VALIDATION_TABLE_VERSION = 1  # bump when the diagnostics change meaning, so old rows are recomputed


@dataclass(kw_only=True)
class ValidateConfig:
    """``[build.validate]``: pose validation (histscene.review.validation; docs/VALIDATION.md)."""

    renderer: str = "auto"  # auto (neural when a TensoRF is trained, else sparse) | sparse | neural
    modern_sample: int = 20  # contemporary images scored as Table 3's "Modern" column (paper: a sample)
    seed: int = 0  # seeds the contemporary sample
    overlay_long_side: int = 960  # px of the reprojected-points overlay
    diagnostics: DiagnosticsConfig = field(default_factory=DiagnosticsConfig)
    prescreen: PrescreenConfig = field(default_factory=PrescreenConfig)

    CHOICES: ClassVar[dict] = {"renderer": RENDERER_CHOICES}

    def __post_init__(self) -> None:
        check_choices(type(self), vars(self), "build.validate")

    def digest(self) -> str:
        """What a validation row depends on: the diagnostics settings and the table version."""
        d = dataclasses.asdict(self)
        # thresholds change only the proposals; the sample and the renderer choice do not change a row's
        # meaning (the renderer that ran is part of each row's key)
        for k in ("prescreen", "modern_sample", "seed", "renderer"):
            d.pop(k)
        d["version"] = VALIDATION_TABLE_VERSION
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


# the stages `histscene build` runs by default (histscene.build.pipeline.STAGES has them all)
DEFAULT_STAGES = ("ingest", "reconstruct", "align", "register", "filter", "validate", "split", "audit")


@dataclass(kw_only=True)
class BuildConfig:
    stages: list[str] = field(default_factory=lambda: list(DEFAULT_STAGES))  # run in order; `neural` is optional
    reconstruct: ReconstructConfig = field(default_factory=ReconstructConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    register: RegisterConfig = field(default_factory=RegisterConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    neural: NeuralConfig = field(default_factory=NeuralConfig)
    validate: ValidateConfig = field(default_factory=ValidateConfig)


@dataclass(kw_only=True)
class SceneConfig:
    name: str  # folder-safe scene name: [a-z0-9-]
    title: str = ""  # human-readable name
    origin: Origin  # geodetic origin of the scene's ENU frame
    area: Area = field(default_factory=Area)
    historic_before_year: int | None = 1960  # date cut-off for "historic" sources
    sources: list[SourceConfig] = field(default_factory=list)
    build: BuildConfig = field(default_factory=BuildConfig)

    def source(self, kind: str) -> SourceConfig | None:
        return next((s for s in self.sources if s.kind == kind), None)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def digest(self, *parts: str) -> str:
        """Short hash of (a part of) the config, to tell whether a finished stage is still valid."""
        data = self.to_dict()
        for p in parts:
            data = data[p] if isinstance(data, dict) and p in data else getattr(data, p)
        return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:16]


# --------------------------------------------------------------------------- loading


def _convert(tp, value, where: str):
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        return from_dict(tp, value, where)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _convert(args[0], value, where)
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__}")
        (arg,) = typing.get_args(tp) or (Any,)
        return [_convert(arg, v, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is dict or tp is Any:
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def from_dict(cls, data: dict, where: str = "config"):
    """Build a kw-only dataclass from a dict, with errors that name the offending key."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    renamed = getattr(cls, "RENAMED", {})
    moved = sorted(k for k in unknown if k in renamed)
    if moved:
        file, sep, path = where.partition(".build.")
        path = f"build.{path}" if sep else where
        table, _, key = renamed[moved[0]].rpartition(".")
        also = f" (also moved: {', '.join(moved[1:])})" if len(moved) > 1 else ""
        raise ConfigError(
            f"{file}: {path}.{moved[0]} has moved to {path}.{renamed[moved[0]]}: set {key} in [{path}.{table}]{also}"
        )
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}; known: {sorted(fields)}")
    kwargs = {k: _convert(hints[k], v, f"{where}.{k}") for k, v in data.items()}
    check_choices(cls, kwargs, where)
    check_ranges(cls, kwargs, where)
    if hasattr(cls, "check_values"):
        cls.check_values(kwargs, where)
    missing = [
        n
        for n, f in fields.items()
        if n not in kwargs and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise ConfigError(f"{where}: missing required key(s) {missing}")
    return cls(**kwargs)


def parse_scene_config(data: dict, where: str) -> SceneConfig:
    """A SceneConfig from the TOML document's dict (``[scene]`` table plus ``[[sources]]``, ``[build]``)."""
    data = dict(data)
    scene = dict(data.pop("scene", {}))
    scene.update(data)  # [[sources]] and [build] sit at top level
    cfg = from_dict(SceneConfig, scene, where)
    validate(cfg, where)
    return cfg


def validate(cfg: SceneConfig, where: str) -> None:
    import re

    if not re.fullmatch(r"[a-z0-9][a-z0-9-]*", cfg.name):
        raise ConfigError(f"{where}: scene.name {cfg.name!r} must be lower-case letters, digits and '-'")
    if not (-90 <= cfg.origin.lat <= 90 and -180 <= cfg.origin.lon <= 180):
        raise ConfigError(f"{where}: scene.origin ({cfg.origin.lat}, {cfg.origin.lon}) is not a valid lat/lon")
    if cfg.area.bbox is not None:
        if len(cfg.area.bbox) != 4:
            raise ConfigError(f"{where}: scene.area.bbox must be [min_lon, min_lat, max_lon, max_lat]")
        x0, y0, x1, y1 = cfg.area.bbox
        if not (x0 < x1 and y0 < y1):
            raise ConfigError(
                f"{where}: scene.area.bbox {cfg.area.bbox} is impossible: need min_lon < max_lon and min_lat < max_lat"
            )
        if not (x0 <= cfg.origin.lon <= x1 and y0 <= cfg.origin.lat <= y1):
            raise ConfigError(f"{where}: scene.origin lies outside scene.area.bbox {cfg.area.bbox}")
    elif cfg.area.radius_m is not None and cfg.area.radius_m <= 0:
        raise ConfigError(f"{where}: scene.area.radius_m must be positive, got {cfg.area.radius_m}")
    for i, s in enumerate(cfg.sources):
        if s.role not in ("contemporary", "historic", "both"):
            raise ConfigError(f"{where}: sources[{i}].role {s.role!r} must be contemporary, historic or both")


def load_config(path: str | Path) -> SceneConfig:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such scene config") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML ({err})") from err
    return parse_scene_config(data, str(path))


def builtin_scenes() -> dict[str, Path]:
    """Built-in scene configs shipped in histscene/scenes/*.toml, by name."""
    folder = resources.files("histscene") / "scenes"
    return {Path(p.name).stem: Path(str(p)) for p in folder.iterdir() if p.name.endswith(".toml")}


def get_scene_config(name_or_path: str) -> SceneConfig:
    """A built-in scene by name, or a config file by path."""
    scenes = builtin_scenes()
    if name_or_path in scenes:
        return load_config(scenes[name_or_path])
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return load_config(p)
    raise ConfigError(
        f"unknown scene {name_or_path!r}: not a built-in scene ({', '.join(sorted(scenes))}) nor a config file"
    )


def dump_toml(cfg: SceneConfig) -> str:
    """Serialise a config back to TOML (the resolved config saved next to the outputs)."""
    d = cfg.to_dict()
    scene = {k: v for k, v in d.items() if k not in ("sources", "build")}
    out: list[str] = []

    def emit_table(prefix: str, table: dict) -> None:
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in table.items() if isinstance(v, dict)}
        out.append(f"[{prefix}]")
        for k, v in scalars.items():
            if v is not None:
                out.append(f"{k} = {_toml_value(v)}")
        out.append("")
        for k, v in subs.items():
            emit_table(f"{prefix}.{k}", v)

    emit_table("scene", scene)
    for s in d["sources"]:
        out.append("[[sources]]")
        out.append(f"kind = {_toml_value(s['kind'])}")
        out.append(f"role = {_toml_value(s['role'])}")
        if s["options"]:
            out.append("[sources.options]")
            for k, v in s["options"].items():
                out.append(f"{k} = {_toml_value(v)}")
        out.append("")
    emit_table("build", d["build"])
    return "\n".join(out)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items() if x is not None) + " }"
    raise TypeError(f"cannot write {v!r} as TOML")
