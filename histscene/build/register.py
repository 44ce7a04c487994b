"""Stage *register*: historic photographs into the contemporary model by SIFT and PnP-RANSAC.

One photo's registration is :mod:`histscene.build.register_photo`. For each historic image: contrast normalisation
and SIFT at a higher resolution and feature budget than the contemporary images (:mod:`histscene.build.sift`) ->
matches to the features of the contemporary images that observe model points (:mod:`histscene.build.point_index`) ->
PnP-RANSAC with the focal length unknown, guided matching, refinement and the acceptance rule
(:mod:`histscene.build.pose_solve`); optionally, photos not registered directly through registered historic photos
(:mod:`histscene.build.propagation`); optionally, the historic photos reconstructed among themselves and attached to
the model in one adjustment (:mod:`histscene.build.joint`).

Per-image results go to ``registration/work/<image id>.json`` as they finish, so an interrupted run resumes;
the table ``registration/historic.parquet`` is written at the end.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap
from tqdm import tqdm

from histscene.build.align import read_alignment
from histscene.build.ingest import read_manifest
from histscene.build.learned.choice import scene_choice
from histscene.build.point_index import PointIndex
from histscene.build.pose_solve import Registration
from histscene.build.propagation import load_keep, propagate, save_keep
from histscene.build.register_photo import (  # noqa: F401 (re-exported)
    FEATURES,
    ground_height,
    learned_rule,
    method_description,
    register_image,
    register_learned,
)
from histscene.build.sift import feature_stream
from histscene.build.uncertainty import read_alignment_deltas
from histscene.config import RegisterConfig, SceneConfig
from histscene.io import load_model, read_rgb
from histscene.layout import SceneLayout, read_json, write_json, write_parquet

log = logging.getLogger("histscene.register")

POSE_CONVENTION = "cam_from_world, OpenCV axes, quaternion (w, x, y, z)"
TIERS = ("exact", "coarse")  # registration tiers (pose_solve.tier), finest first


TABLE_COLUMNS = [
    "image_id", "status", "failure_reason", "qw", "qx", "qy", "qz", "tx", "ty", "tz", "frame", "camera_model",
    "width", "height", "params", "focal_px", "intrinsics_origin", "num_features", "num_matches",
    "num_correspondences", "num_inliers", "inlier_ratio", "reproj_rmse_px", "centre_std_m", "rotation_std_deg",
    "sigma_center_m", "sigma_rotation_deg", "model_sigma_center_m", "model_sigma_rotation_deg", "tier",
    "provenance", "seconds",
]  # fmt: skip


def to_row(image_id: str, rec: Registration, frame: str) -> dict:
    """A registration-table row; a failed or refused image keeps NaN pose columns (no substitute pose)."""
    registered = rec.status == "registered"
    q = rec.qvec_wxyz if registered else None
    t = rec.tvec if registered else None

    def value(v, default):
        return default if v is None else v

    row = {
        "image_id": image_id,
        "status": "registered" if registered else "failed",
        "failure_reason": rec.failure_reason,
        "qw": q[0] if q else np.nan, "qx": q[1] if q else np.nan,
        "qy": q[2] if q else np.nan, "qz": q[3] if q else np.nan,
        "tx": t[0] if t else np.nan, "ty": t[1] if t else np.nan, "tz": t[2] if t else np.nan,
        "frame": frame,
        "camera_model": rec.camera_model if registered else None,
        "width": rec.width, "height": rec.height,
        "params": json.dumps(rec.params) if registered else None,
        "focal_px": value(rec.focal_px, np.nan) if registered else np.nan,
        "intrinsics_origin": rec.intrinsics_origin if registered else None,
        "num_features": value(rec.num_features, 0),
        "num_matches": value(rec.num_matches, 0),
        "num_correspondences": value(rec.num_correspondences, 0),
        "num_inliers": value(rec.num_inliers, 0),
        "inlier_ratio": value(rec.inlier_ratio, np.nan),
        "reproj_rmse_px": value(rec.reproj_rmse_px, np.nan),
        "centre_std_m": value(rec.centre_std_m, np.nan),
        "rotation_std_deg": value(rec.rotation_std_deg, np.nan),
        "sigma_center_m": value(rec.sigma_center_m, np.nan),
        "sigma_rotation_deg": value(rec.sigma_rotation_deg, np.nan),
        "model_sigma_center_m": value(rec.model_sigma_center_m, np.nan),
        "model_sigma_rotation_deg": value(rec.model_sigma_rotation_deg, np.nan),
        "tier": rec.tier if registered else None,
        "provenance": json.dumps(value(rec.provenance, {})),
        "seconds": value(rec.seconds, np.nan),
    }  # fmt: skip
    return row


@dataclasses.dataclass(kw_only=True)
class _Context:
    """What every photo of one register run shares."""

    cfg: RegisterConfig
    layout: SceneLayout
    model: pycolmap.Reconstruction
    metric: bool  # the alignment is metric: poses in ENU metres
    frame: str  # enu | model: the frame the poses are in
    ground_z: float  # the scene's ground level (ENU z), model units
    settings: str  # the reuse key of the records (config digest and alignment)
    sift: bool  # SIFT registration against the model's SIFT tracks
    learned: bool  # learned registration (alone or where SIFT fails)
    learned_model: bool  # the model's tracks are learned features
    alignment: list = dataclasses.field(default_factory=list)  # resampled ENU transforms (calibrated σ)
    index: PointIndex | None = None
    matcher: object | None = None  # histscene.build.learned.LearnedMatcher
    frames: object | None = None  # histscene.build.learned.ContemporaryFrames


def learned_keep_path(layout: SceneLayout, image_id: str) -> Path:
    """Where a photo's learned features and correspondences are saved for joint registration."""
    return layout.registration_work / f"{image_id}.learned.npz"


def _joint_learned(ctx: _Context) -> bool:
    """Joint registration runs on the learned features (wherever the register stage uses them)."""
    return ctx.cfg.joint.enabled and ctx.learned and not ctx.cfg.naive


def _resume(ctx: _Context, manifest: pd.DataFrame, overwrite: bool) -> tuple[dict[str, Registration], list]:
    """The records still valid from an earlier run (same settings), and the manifest rows still to register.

    A learned-feature record without its saved features is registered again when joint registration needs them.
    """
    records, pending = {}, []
    for row in manifest.itertuples():
        out = ctx.layout.registration_work / f"{row.image_id}.json"
        if out.exists() and not overwrite:
            try:
                prev = read_json(out)
                lacks_keep = (
                    _joint_learned(ctx)
                    and prev.get("features") == "aliked-lightglue"
                    and load_keep(learned_keep_path(ctx.layout, row.image_id)) is None
                )
                if prev.get("settings") == ctx.settings and not lacks_keep:
                    records[row.image_id] = Registration.from_json(prev, str(out))
                    continue
            except ValueError:
                pass  # a damaged partial result is recomputed
        pending.append(row)
    return records, pending


def _feature_paths(cfg: RegisterConfig, layout: SceneLayout) -> tuple[bool, bool, bool]:
    """(sift, learned, learned_model): which registrations run, checked against how the model was built."""
    recon = read_json(layout.reconstruct_report) if layout.reconstruct_report.exists() else {}
    learned_model = recon.get("features") == "aliked-lightglue"
    if learned_model and cfg.features != "sift":
        from histscene.build.learned import features_tag

        built = (recon.get("learned_matching") or {}).get("features_tag")
        if built != features_tag(cfg):
            raise ValueError(
                f"{layout.reconstruct_report}: the model's tracks are learned features {built!r}, but "
                f"build.register asks for {features_tag(cfg)!r} (build.register.learned max_keypoints / max_side): "
                "use the reconstruct stage's settings, or rebuild it"
            )
    learned = cfg.features != "sift" and not cfg.naive
    sift = cfg.features != "aliked-lightglue" and not learned_model  # a learned model has no SIFT tracks
    if learned_model and not learned:
        raise ValueError(
            f"{layout.model_dir}: reconstructed with learned features (build.reconstruct.features), so its tracks "
            "are not SIFT features: register with build.register.features = 'aliked-lightglue' (not naive)"
        )
    return sift, learned, learned_model


def _prepare(ctx: _Context) -> None:
    """The SIFT point index and the learned matcher with its contemporary frames, as the run needs them."""
    if ctx.learned:
        from histscene.build.learned import ContemporaryFrames, LearnedMatcher, weights_dir

        ctx.matcher = LearnedMatcher(ctx.cfg)
        log.info(f"register: ALIKED + LightGlue on {ctx.matcher.device} (weights in {weights_dir(ctx.cfg)})")
        ctx.frames = ContemporaryFrames(ctx.model, ctx.layout, ctx.matcher, learned_model=ctx.learned_model)
    if ctx.sift:
        t0 = time.perf_counter()
        ctx.index = PointIndex.build(ctx.model, ctx.layout.database)
        n = len(ctx.index.descriptors)
        log.info(f"register: index of {n} observations built in {time.perf_counter() - t0:.1f} s")


def _register_one(ctx: _Context, row, features) -> Registration:
    """One photo: SIFT (its features from the ``features`` stream), then learned where configured."""
    cfg, work = ctx.cfg, ctx.layout.registration_work
    path = ctx.layout.abs(row.path)
    if not path.exists():
        return Registration(width=0, height=0, failure_reason=f"image file {path} is missing")
    rec = None
    if ctx.sift:
        kp, desc, w, h, extract_s = next(features)
        keep: dict = {}
        rec = register_image(None, ctx.index, cfg, metric=ctx.metric, ground_z=ctx.ground_z, keep=keep,
                             features=(kp, desc), size=(w, h), alignment=ctx.alignment)  # fmt: skip
        rec.extract_seconds = extract_s
        rec.features = "sift"
        save_keep(work / f"{row.image_id}.npz", keep)
    if ctx.learned and (rec is None or rec.status != "registered"):
        sift_rec, keep = rec, {}
        rec = register_learned(
            path, ctx.frames, ctx.matcher, cfg, metric=ctx.metric, ground_z=ctx.ground_z, alignment=ctx.alignment,
            keep=keep,
        )  # fmt: skip
        save_keep(learned_keep_path(ctx.layout, row.image_id), keep)
        rec.features = "aliked-lightglue"
        if sift_rec is not None:  # what SIFT found first (sift+aliked-lightglue)
            rec.sift_attempt = {k: getattr(sift_rec, k) for k in ("status", "failure_reason", "num_inliers")}
    return rec


def _register_pending(ctx: _Context, pending: list, records: dict[str, Registration]) -> None:
    """Register the pending photos, each record written as it finishes."""
    work = ctx.layout.registration_work
    present = [str(ctx.layout.abs(r.path)) for r in pending if ctx.layout.abs(r.path).exists()]
    with feature_stream(present if ctx.sift else [], ctx.cfg) as features:
        for row in tqdm(pending, desc="register historic", unit="img", disable=None):
            t0 = time.perf_counter()
            rec = _register_one(ctx, row, features)
            rec.seconds = time.perf_counter() - t0
            rec.provenance = {
                "method": method_description(ctx.cfg, rec.features),
                "reached": "direct" if rec.status == "registered" else None,
                "pose_frame": ctx.frame,
            }
            rec.settings = ctx.settings
            write_json(work / f"{row.image_id}.json", rec.to_json())
            records[row.image_id] = rec
            if rec.status != "registered":
                log.debug(f"register: {row.image_id}: {rec.failure_reason}")


def _propagate(ctx: _Context, records: dict[str, Registration]) -> int:
    """Joint registration of the photos left unregistered; their new records are written. Returns how many."""
    cfg, work = ctx.cfg, ctx.layout.registration_work
    if not (
        cfg.propagation.enabled
        and ctx.sift
        and not cfg.naive
        and any(r.status != "registered" for r in records.values())
    ):
        return 0
    keeps = {i: k for i in records if (k := load_keep(work / f"{i}.npz")) is not None}
    if ctx.index is None:
        ctx.index = PointIndex.build(ctx.model, ctx.layout.database)
    before = {i: r.status for i, r in records.items()}
    t0 = time.perf_counter()
    n = propagate(keeps, records, ctx.index, cfg, metric=ctx.metric, ground_z=ctx.ground_z, alignment=ctx.alignment)
    for image_id, rec in records.items():
        if before[image_id] != "registered" and rec.status == "registered":
            rec.provenance = {
                "method": method_description(cfg) + " + tracks carried over from registered historic photos",
                "reached": "through historic",
                "via": rec.via or {},
                "pose_frame": ctx.frame,
            }
            rec.settings = ctx.settings
            rec.seconds = rec.seconds or 0.0
            write_json(work / f"{image_id}.json", rec.to_json())
            save_keep(work / f"{image_id}.npz", keeps[image_id])
    log.info(f"register: {n} more through other historic photos ({time.perf_counter() - t0:.0f} s)")
    return n


def _learned_keeps(
    ctx: _Context, records: dict[str, Registration], paths: dict[str, str]
) -> tuple[dict[str, dict], dict[int, np.ndarray]]:
    """The photos' learned features and correspondences for joint registration, with one point-id space:
    (keeps by photo id, point id -> (3,) model frame).

    Each photo's triangulated points get ids of their own (photo by photo, in id order). A photo without saved
    learned features (registered by SIFT first) has no cross-temporal observations of the learned path: it is
    left out, or with ``joint.bridges`` it gets its ALIKED features now and takes part in the sub-model through
    its historic matches only. ``paths``: photo id -> its image, relative to the scene folder.
    """
    if ctx.matcher is None:
        from histscene.build.learned import LearnedMatcher

        ctx.matcher = LearnedMatcher(ctx.cfg)
    keeps, xyz, base = {}, {}, 0
    for photo in sorted(records):
        keep = load_keep(learned_keep_path(ctx.layout, photo))
        if keep is None and not ctx.cfg.joint.bridges:
            continue
        if keep is None:
            path = ctx.layout.abs(paths[photo])
            if not path.exists():
                continue
            f = ctx.matcher.extract(read_rgb(path), ctx.cfg.learned.max_side)
            keep = {"kp": f.kp, "desc": f.desc, "size": np.array(f.size)}
        points = np.asarray(keep.get("xyz", np.zeros((0, 3))), float).reshape(-1, 3)
        for key in ("pid", "inlier_pid"):
            if key in keep:
                keep[key] = np.asarray(keep[key], int) + base
        xyz.update({base + i: p for i, p in enumerate(points)})
        base += len(points)
        keeps[photo] = keep
    return keeps, xyz


def _joint(ctx: _Context, records: dict[str, Registration]) -> tuple[dict[str, Registration], dict | None]:
    """Joint registration (:mod:`histscene.build.joint`): the records combined with the joint ones, and its report.

    On the learned features wherever the register stage uses them (their historic matches by LightGlue, their
    cross-temporal correspondences into the points triangulated for each photo, the learned acceptance rule),
    else on SIFT. Recomputed on every run from the photos' saved features (``registration/work/<id>.npz``,
    ``<id>.learned.npz``); the per-photo records on disk stay the photo-by-photo ones. Report:
    ``registration/joint.json``.
    """
    from histscene.build.joint import combine, register_jointly
    from histscene.build.rigs import duplicate_primary

    cfg = ctx.cfg
    if not cfg.joint.enabled or cfg.naive or not (_joint_learned(ctx) or cfg.joint.sift_path):
        if cfg.joint.enabled and not cfg.naive:
            log.info("register: joint registration runs on the learned features only (build.register.joint.sift_path)")
        ctx.layout.registration_joint.unlink(missing_ok=True)  # an earlier run's report would not describe this one
        return records, None
    manifest = read_manifest(ctx.layout, "historic")
    ids = dict(zip(manifest["path"], manifest["image_id"], strict=True))
    duplicates = {ids[d]: ids[p] for d, p in duplicate_primary(manifest).items()}  # byte-identical photos
    if _joint_learned(ctx):
        from histscene.build.learned import learned_pair_match

        features = "aliked-lightglue"
        keeps, xyz = _learned_keeps(ctx, records, dict(zip(manifest["image_id"], manifest["path"], strict=True)))
        rule, pair_match = learned_rule(cfg), learned_pair_match(ctx.matcher, cfg)
    else:
        features = "sift"
        keeps = {i: k for i in records if (k := load_keep(ctx.layout.registration_work / f"{i}.npz")) is not None}
        if ctx.index is None:
            ctx.index = PointIndex.build(ctx.model, ctx.layout.database)
        xyz, rule, pair_match = ctx.index.xyz, cfg, None
    with tempfile.TemporaryDirectory(dir=ctx.layout.registration_work.parent) as tmp:
        joint, report = register_jointly(
            keeps, records, xyz, rule, metric=ctx.metric, ground_z=ctx.ground_z, tmp=Path(tmp),
            duplicates=duplicates, pair_match=pair_match, alignment=ctx.alignment,
        )  # fmt: skip
    report["features"] = features
    if features == "aliked-lightglue":
        left = sorted(set(records) - set(keeps))
        report["sift_registered"] = {"bridges": cfg.joint.bridges, "left_out": left}
    combined, taken = combine(records, joint, cfg.joint)
    for photo in taken:
        rec, j = combined[photo], combined[photo].joint
        rec.provenance = {
            "method": method_description(cfg, features)
            + " + historic sub-model (COLMAP) attached in one joint adjustment",
            "reached": "jointly",
            "sub_model": j.get("sub_model"),
            "sub_model_photos": j.get("sub_model_photos"),
            "cross_temporal_observations": {
                "photo": j.get("cross_temporal_photo"), "sub_model": j.get("cross_temporal_sub_model"),
            },
            "pose_frame": ctx.frame,
        }  # fmt: skip
        rec.settings = ctx.settings
        rec.seconds = report["seconds"]
    report["combine"] = cfg.joint.combine
    report["registered_jointly"] = sorted(taken)
    report["photos"] = {
        photo: {k: v for k, v in (combined[photo].joint or {}).items() if k not in ("qvec_wxyz", "tvec")}
        | {"pose": {"qvec_wxyz": j.qvec_wxyz, "tvec": j.tvec}, "focal_px": j.focal_px}
        | {"alone": {k: getattr(records[photo], k) for k in ("status", "centre_std_m", "rotation_std_deg")}}
        for photo, j in joint.items()
    }
    write_json(ctx.layout.registration_joint, report)
    log.info(f"register: {len(taken)} more photos registered jointly ({report['seconds']:.0f} s)")
    return combined, report


def _summary(ctx: _Context, records: dict[str, Registration], table: pd.DataFrame, n_propagated: int) -> dict:
    """The stage report ``registration/report.json``."""
    cfg = ctx.cfg
    registered = [r for r in records.values() if r.status == "registered"]
    n_reg = len(registered)
    refused = sum(1 for r in records.values() if r.status == "refused")
    return {
        "historic": len(table),
        "registered": n_reg,
        "refused_by_acceptance_rule": refused,
        "failed": len(table) - n_reg - refused,
        "frame": ctx.frame,
        "pose_convention": POSE_CONVENTION,
        "naive": cfg.naive,
        "features": "sift" if cfg.naive else cfg.features,
        "registered_by_features": dict(Counter(r.features or "sift" for r in registered)),
        "registered_by_tier": {t: sum(r.tier == t for r in registered) for t in TIERS},
        "learned_weights": ctx.matcher.weights if ctx.matcher is not None else None,
        "through_historic": n_propagated,
        "jointly": sum(1 for r in registered if (r.provenance or {}).get("reached") == "jointly"),
        "median_inliers": float(table.loc[table.status == "registered", "num_inliers"].median()) if n_reg else 0.0,
        "median_pose_inliers_after_guided_matching": (
            float(np.median([r.num_pose_inliers or 0 for r in registered])) if n_reg else 0.0
        ),
    }


def check(*, scene: SceneConfig) -> None:
    """Before anything is written: the features resolve (``auto`` against the installed weights), and learned
    features asked for have their checkpoint files."""
    choice = scene_choice(scene)
    if choice.register != "sift":
        from histscene.build.learned.weights import weight_paths

        weight_paths(dataclasses.replace(scene.build.register, features=choice.register))


def per_photo_digest(scene: SceneConfig) -> str:
    """The digest of ``[build.register]`` that a photo's own record depends on: all of it but ``[.joint]``.

    Joint registration runs after every photo's own, so a change there (or a new joint setting) reuses them."""
    register = scene.to_dict()["build"]["register"]
    register.pop("joint", None)
    return hashlib.sha256(json.dumps(register, sort_keys=True, default=str).encode()).hexdigest()[:16]


def run(*, scene: SceneConfig, layout: SceneLayout, overwrite: bool = False) -> dict:
    """Register every historic photo of the manifest; writes the records, the table and the report."""
    choice = scene_choice(scene)
    if choice.warning:
        log.warning(f"register: {choice.warning}")
    cfg = dataclasses.replace(scene.build.register, features=choice.register)
    alignment = read_alignment(layout)
    metric = bool(alignment["metric"])
    model = load_model(layout, frame="enu")
    layout.registration_work.mkdir(parents=True, exist_ok=True)
    spread = hashlib.sha256(json.dumps(alignment.get("bootstrap"), sort_keys=True).encode()).hexdigest()[:12]
    settings = json.dumps(
        {
            "register": per_photo_digest(scene),
            "features": cfg.features,
            "model": alignment["enu_from_model"],
            "alignment": spread,
        }
    )
    sift, learned, learned_model = _feature_paths(cfg, layout)
    ctx = _Context(
        cfg=cfg, layout=layout, model=model, metric=metric, frame="enu" if metric else "model",
        ground_z=ground_height(model), settings=settings, sift=sift, learned=learned, learned_model=learned_model,
        alignment=read_alignment_deltas(alignment),
    )  # fmt: skip
    records, pending = _resume(ctx, read_manifest(layout, "historic"), overwrite)
    if any(layout.abs(row.path).exists() for row in pending):
        _prepare(ctx)
    _register_pending(ctx, pending, records)
    n_propagated = _propagate(ctx, records)
    records, _ = _joint(ctx, records)
    table = pd.DataFrame([to_row(i, r, ctx.frame) for i, r in records.items()], columns=TABLE_COLUMNS)
    write_parquet(layout.registration, table)
    summary = {**_summary(ctx, records, table, n_propagated), "features_choice": choice.to_json()}
    write_json(layout.registration_report, summary)
    n_reg, refused = summary["registered"], summary["refused_by_acceptance_rule"]
    jointly = f", {summary['jointly']} of them jointly" if summary["jointly"] else ""
    log.info(
        f"register: {n_reg}/{len(table)} historic images registered{jointly} ({refused} refused by the acceptance rule)"
    )
    return summary


def read_registration(layout: SceneLayout) -> pd.DataFrame:
    if not layout.registration.exists():
        raise FileNotFoundError(f"{layout.registration} is missing: run the register stage first")
    return pd.read_parquet(layout.registration)
