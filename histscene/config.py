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
from typing import Any

from histscene.errors import HistsceneError


class ConfigError(HistsceneError):
    """A scene config that cannot be used; the message names the file and the key."""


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
class ReconstructConfig:
    max_image_size: int = 1024  # px, long side for SIFT extraction (COLMAP's default is 3200; 1024 is ample)
    max_num_features: int = 4096  # SIFT features per image
    pairing: str = "auto"  # auto | exhaustive | spatial | sequential | pano (stitch-aware, histscene/build/rigs.py)
    pano_neighbours: int = 6  # pano pairing: nearest other panoramas whose frames are all paired (REGISTRATION.md)
    match_max_ratio: float = 0.8  # SIFT ratio test of contemporary matching (COLMAP's default)
    pano_match_max_ratio: float = 0.8  # ... with pano pairing (0.9: 10x the points, but a collapsed model)
    focal_from_panoramas: bool = True  # pano pairing: focal prior from pure-rotation homographies in a panorama
    pano_rigs: bool = True  # pano pairing: each panorama a camera rig (one centre; frame rotations as below)
    estimate_missing_headings: bool = False  # rigs: headings of frames without one from homographies (hurt here)
    # rigs: a frame without a numeric heading joins its panorama's rig at the rotation of its homography to the
    # sibling it shares the most verified matches with (no level-camera assumption); the images are then trusted
    # over a recorded heading range. Takes precedence over estimate_missing_headings. montbenon-dev, learned:
    # 170 -> 193/210 frames in the model, 2 -> 6/39 archival photos registered (REGISTRATION.md)
    rotations_from_best_sibling: bool = True  # rigs: heading-less frames placed by their best sibling's homography
    # rigs: every frame's rotation in its panorama from the homographies of all its sibling pairs (rotation
    # averaging; the vertical from the axis the frames turn about, the yaw fitted to the recorded headings).
    # Supersedes the option above. montbenon-dev: every frame was cut 20° above the horizon (REGISTRATION.md)
    rotations_from_homographies: bool = True  # rigs: frame rotations from sibling homographies, not headings
    sibling_min_inliers: int = 100  # homography inliers (3 px) a sibling pair needs for the two options above
    mapper_preset: str = "auto"  # auto | default | rig (reconstruct.MAPPER_PRESETS; auto: rig when rigs are used)
    pose_priors: bool = False  # GPS positions as mapper position priors (use_prior_position); see REGISTRATION.md
    prior_sigma_m: float = 5.0  # one-sigma horizontal GPS error of a position prior (street-level GPS, metres)
    prior_sigma_up_m: float = 10.0  # one-sigma vertical error: no altitude in most sources, height is assumed
    prior_height_m: float = 2.5  # assumed camera height above the origin for priors (car-mounted ~2.5 m)
    exhaustive_max_images: int = 40  # 'auto' goes exhaustive up to this many images (n²/2 pairs; see benchmark/)
    spatial_neighbours: int = 20  # GPS neighbours per image for spatial pairing
    spatial_max_distance_m: float = 80.0  # never pair images whose GPS positions are farther apart
    num_threads: int = -1  # SIFT extraction and matching (-1: all cores); the same results with any number
    map_threads: int = 1  # mapping + bundle adjustment; more is faster on big scenes, but then runs differ slightly
    seed: int = 0  # COLMAP random seed (mapping, and the matches' geometric verification): runs repeat exactly
    camera_model: str = "SIMPLE_RADIAL"  # per-image camera model for contemporary images
    mapper: str = "auto"  # auto | incremental | known_poses (GPS + heading poses refined; auto: pano ids + headings)
    reuse_matches: bool = False  # keep a matched sfm/database.db of the same images (skip extraction/matching)
    known_pose_height_m: float = 2.5  # known poses: camera height above the origin (car / tripod ~2.5 m)
    known_pose_initial_angle_deg: float = 8.0  # first triangulation's angular tolerance (GPS is metres off)
    known_pose_rounds: int = 8  # BA + filter + retriangulate rounds, tolerance down to 2° / 4 px (4: 156 frames)
    known_pose_min_tri_angle_deg: float = 1.5  # known poses: points seen under a smaller angle are dropped
    known_pose_min_matches: int = 12  # known poses: verified inliers for a pair to count (rig preset's value)
    known_pose_pnp_min_inliers: int = 15  # known poses: PnP inliers for a frame without heading (rig preset)
    known_pose_pnp_max_offset_m: float = 3.0  # a PnP-registered frame must lie this close to its panorama
    known_pose_centre_rotation: bool = True  # known poses: a heading-less frame at its panorama's centre: rotation only
    known_pose_heading_margin_deg: float = 10.0  # known poses: a frame with a heading range must face within it ± this
    known_pose_min_frame_points: int = 15  # known poses: a rig frame needs this many observations to stay
    known_pose_refine_focal: bool = False  # known poses: focal fixed at the panorama self-calibration
    # known poses: False holds every rig frame's rotation where the rigs start it (sibling homographies, else its
    # heading as a level camera) and refines positions only; on montbenon-dev with level headings that
    # registered 0 archival photos against 5 (REGISTRATION.md)
    known_pose_refine_rotation: bool = True  # known poses: False holds rig rotations at their start (worse here)
    known_pose_gps_prior: bool = True  # known poses: GPS position priors (prior_sigma_m, _up_m) fix the BA gauge
    known_pose_guided_matching: bool = True  # known poses: re-match posed pairs along epipolar lines, map again
    known_pose_guided_band_px: float = 4.0  # guided matching: max distance to the pose's epipolar line, px
    known_pose_guided_ratio: float = 0.8  # guided matching: best vs second-best candidate on the band (Lowe)
    known_pose_guided_max_distance: float = 0.7  # guided matching: cap on unit-descriptor L2 distance (SIFT)
    # learned features (ALIKED + LightGlue, the build.register.learned_* settings) for the known-pose model
    features: str = "sift"  # sift | aliked-lightglue (known-pose mapping only; REGISTRATION.md §1.2)
    learned_pair_max_distance_m: float = 40.0  # learned matching: frames of panoramas this close whose views overlap
    learned_min_pair_inliers: int = 15  # learned matching: a pair is kept with this many fundamental-matrix inliers


@dataclass(kw_only=True)
class AlignConfig:
    ransac_threshold_m: float = 8.0  # ~3 sigma of street-level GPS noise (a few metres per axis)
    max_median_residual_m: float = 5.0  # quality gate: median GPS residual after alignment
    min_inliers: int = 5  # quality gate: GPS positions consistent with the Sim3
    use_altitude: bool = False  # GPS altitude is too noisy for most sources; fit on a 2-D-weighted gravity
    camera_height_m: float = 1.6  # assumed height above ground for street-level images without altitude


@dataclass(kw_only=True)
class RegisterConfig:
    preprocess: str = "clahe"  # none | clahe | gamma | gamma+clahe: tone normalisation for grey, faded scans
    matching: str = "global"  # global (one index of all observations) | retrieval (top-k frames; REGISTRATION.md)
    retrieval_top_k: int = 12  # retrieval: contemporary frames matched pairwise per historic photo
    verify_max_error_px: float = 4.0  # retrieval: fundamental-matrix RANSAC threshold per pair, px
    min_pair_inliers: int = 20  # retrieval/propagation: a pair counts only with this many verified matches
    min_pair_inlier_ratio: float = 0.35  # ... and this share of its ratio-test matches (random: ~0.2 on real data)
    propagate: bool = False  # joint registration through registered historic photos (off: 1 false accept on demo)
    propagation_rounds: int = 2  # a photo registered through others can anchor more in the next round
    anchor_max_centre_std_m: float = 0.5  # propagation: anchors need a pose twice as certain as the acceptance rule
    anchor_max_rotation_std_deg: float = 0.5  # (an imprecise pose's 8 px PnP inliers include wrong tracks)
    min_direct_inliers_propagated: int = 12  # anchoring validated: own direct matches agreeing with the pose
    border_frac: float = 0.0  # drop features this close to the edges (× size): mounts, captions (REGISTRATION.md)
    upright: bool = False  # SIFT without orientation (archival views are upright; contemporary SIFT is not)
    domain_size_pooling: bool = False  # DSP-SIFT descriptors for the historic photos
    estimate_affine_shape: bool = False  # affine-adapted SIFT for the historic photos
    clahe_clip: float = 3.0  # CLAHE clip limit (OpenCV units)
    max_image_size: int = 1600  # px: historic photos get more resolution than contemporary ones
    max_num_features: int = 8192  # historic photos get more features
    ratio_test: float = 0.85  # Lowe ratio; relaxed, then strict geometric verification
    max_error_px: float = 8.0  # PnP-RANSAC inlier threshold, px (at full resolution)
    guided_rounds: int = 2  # guided matching around the PnP pose (0: off); a round stays only if it adds inliers
    guided_radius_px: float = 4.0  # guided matching: search radius around each projected model point, px
    guided_ratio: float = 0.9  # guided matching: best vs second-best candidate point (few candidates per feature)
    guided_max_distance: float = 200.0  # guided matching: descriptor L2 cap (uint8 RootSIFT, norm 512; REGISTRATION.md)
    guided_min_inliers: int = 12  # guided matching starts from a PnP pose with at least this many inliers
    min_inliers: int = 30  # acceptance rule: absolute minimum of PnP inliers
    min_inlier_ratio: float = 0.2  # acceptance rule: inliers / 2D-3D correspondences
    max_rmse_px: float = 3.0  # acceptance rule: inliers' reprojection RMSE, px of the image the features came from
    refine_principal_point: bool = True  # archival prints are cropped: refine f, cx, cy with the pose (refine.py)
    pp_prior_frac: float = 0.05  # one-sigma prior of the principal point around the centre, × image size
    max_centre_std_m: float = 1.0  # acceptance rule: camera-centre standard deviation from the refinement (metric)
    max_rotation_std_deg: float = 1.0  # acceptance rule: rotation standard deviation from the refinement
    min_depth_spread: float = 0.05  # acceptance rule: (p90 - p10) / median inlier depth; below: focal ~ distance
    max_height_m: float = 120.0  # acceptance rule: camera height above the scene's ground (ENU z)
    min_height_m: float = -5.0  # acceptance rule: not below ground
    naive: bool = False  # the plain pipeline: no preprocessing, default SIFT, matches only to few images
    feature_workers: int = 2  # processes extracting historic SIFT ahead of matching (1: none; SIFT holds the GIL)
    features: str = "sift"  # sift | aliked-lightglue | sift+aliked-lightglue (learned where SIFT fails; §2.1)
    learned_weights_dir: str = ""  # folder of the two checkpoints; empty: $HISTSCENE_LIGHTGLUE_WEIGHTS, else torch hub
    learned_device: str = "auto"  # auto (CUDA when available) | cpu | cuda
    learned_max_keypoints: int = 2048  # ALIKED keypoints per image
    learned_max_side: int = 1024  # px: images downscaled to this long side for ALIKED
    learned_top_k: int = 10  # contemporary frames matched by LightGlue per photo (most mutual nearest neighbours)
    learned_min_pair_inliers: int = 25  # a frame counts with this many fundamental-matrix inliers
    learned_min_angle_deg: float = 1.5  # triangulation: smallest angle between the two widest rays
    learned_covisible_after: int = 3  # triangulation: after this many verified frames (or the retrieved ones) ...
    learned_covisible_frames: int = 3  # ... also match each one's best covisible model frames at other positions
    learned_max_rmse_px: float = 4.0  # acceptance rule with learned features (keypoints + triangulated points)


@dataclass(kw_only=True)
class FilterConfig:
    alpha: float = 1.5  # paper Sec. 3.2: keep if nearest-historic distance <= alpha * max historic pairwise
    embedder: str = "clip"  # a key of histscene.features.EMBEDDERS; falls back offline with a warning
    # per embedder name, keyword arguments of its class, e.g. {clip = {model_name = "ViT-B-32",
    # pretrained = "openai", checkpoint = "/path/to/weights.bin"}}; empty: the classes' own defaults
    options: dict[str, dict[str, Any]] = field(default_factory=dict)


@dataclass(kw_only=True)
class NeuralConfig:
    preset: str = "cpu"  # tiny | cpu | full (see histscene.neural)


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
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}; known: {sorted(fields)}")
    kwargs = {k: _convert(hints[k], v, f"{where}.{k}") for k, v in data.items()}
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
