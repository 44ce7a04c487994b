"""``[build.register]`` and its sub-tables: the historic registration stage's settings (docs/CONFIG.md).

Re-exported by ``histscene.config``, which assembles them into a scene config.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from histscene.config_checks import ConfigError, check_choices, check_ranges


@dataclass(kw_only=True)
class LearnedConfig:
    """``[build.register.learned]``: ALIKED + LightGlue features (``features`` with ``aliked-lightglue``)."""

    weights_dir: str = ""  # folder of the two checkpoints; empty: $HISTSCENE_LIGHTGLUE_WEIGHTS, else torch hub
    device: str = "auto"  # auto (CUDA when available) | cpu | cuda
    max_keypoints: int = 2048  # ALIKED keypoints per image
    max_side: int = 1024  # long side images are downscaled to for ALIKED, px
    top_k: int = 10  # frames retrieved per photo (most mutual nearest neighbours), matched by LightGlue in turn
    min_pair_inliers: int = 25  # a frame counts with this many fundamental-matrix inliers
    min_angle_deg: float = 1.5  # triangulation: smallest angle between the two widest rays, degrees
    covisible_after: int = 1  # triangulation: after this many verified frames (or the retrieved ones) ...
    covisible_frames: int = 3  # ... also match each one's best covisible model frames at other positions
    covisible_rounds: int = 4  # times frames verified since the last round add theirs (1: once; 0: never)
    enough_frames: int = 6  # stop matching once this many frames are verified, after a covisible round (0: never)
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
