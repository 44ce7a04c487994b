"""Scene configs: kw-only dataclasses loaded from TOML, and the built-in scene registry.

A scene config names a scene, its geodetic origin and area, its image sources and the build options.
The format is documented in docs/CONFIG.md; every field below carries its default and why.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar

from histscene.build.register_config import (  # noqa: F401 (re-exported: the config's public names)
    MATCHING_MODES,
    PREPROCESS_MODES,
    REGISTER_FEATURES,
    AcceptanceConfig,
    GuidedConfig,
    JointConfig,
    LearnedConfig,
    PropagationConfig,
    RegisterConfig,
    UncertaintyConfig,
)
from histscene.config_checks import ConfigError, check_choices, check_ranges  # noqa: F401 (re-exported)
from histscene.neural.config import PRESETS as NEURAL_PRESETS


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
