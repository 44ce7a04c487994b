"""The standard evaluator: predictions file + ground truth -> summary JSON + per-query errors.

Pooling: "pooled" concatenates the queries of every evaluated scene (each query weighs the same, a
micro-average). Translation metrics are pooled over metric scenes only (model units of different scenes
cannot be added); rotation metrics and coverage over all scenes.

Truth: each scene is scored against its exact truth where it has one (the demo), else against the pipeline's
ground truth (``truth="auto"``); a submission made by the ground-truth pipeline itself (metadata
``"ground_truth_pipeline": true``) scored on that pipeline's truth is marked circular.
"""

from __future__ import annotations

import difflib
import hashlib
import os
from pathlib import Path

import numpy as np
import pandas as pd

from histscene import __version__
from histscene.errors import HistsceneError
from histscene.evaluation import metrics
from histscene.evaluation.groundtruth import GroundTruth, load_ground_truth
from histscene.evaluation.predictions import (
    EXTRAS,
    Predictions,
    PredictionsError,
    load_predictions,
    valid_scene_name,
)
from histscene.evaluation.text import write_json_strict
from histscene.evaluation.thresholds import (
    CONVENTION_MIN_GAIN_DEG,
    CONVENTION_MIN_QUERIES,
    CONVENTION_RATIO,
    DEFAULT_THRESHOLDS,
    EVALUATOR_VERSION,
    Thresholds,
)
from histscene.geometry import quat_wxyz_to_matrix
from histscene.layout import atomic_path

SUMMARY_FORMAT = "histscene-eval-summary/1"
SUMMARY_FILE = "summary.json"
PER_QUERY_FILE = "per_query.csv"
POOLING = (
    "micro-average: all queries of all evaluated scenes together, each query weighted equally; "
    "translation metrics over metric scenes only"
)
RECALL_DENOMINATOR = (
    "the queries judged at each threshold (judged_* counts them): every query of the split, except where its "
    "ground truth gives a sigma larger than threshold / sigma_k; failed and missing judged queries count as misses"
)
CIRCULAR_KEY = "ground_truth_pipeline"  # metadata flag of a submission made by the ground-truth pipeline itself
TRUTH_NOTES = {
    "exact": "the scene's exact truth (demo only: its true poses)",
    "pipeline": "the dataset's ground truth (poses registered by the build pipeline)",
}


def evaluate(
    predictions_path: str | os.PathLike,
    *,
    root: str | os.PathLike | None = None,
    scene: str | None = None,
    split: str = "test",
    out_dir: str | os.PathLike | None = None,
    thresholds: Thresholds = DEFAULT_THRESHOLDS,
    truth: str = "auto",
) -> dict:
    """Score a predictions file against the ground truth of ``split``; return the summary dict.

    scene: evaluate this scene only (other scenes' entries are ignored and counted); default: every scene
    named in the predictions. out_dir: where ``summary.json`` and ``per_query.csv`` are written (nothing is
    written when None). truth: "auto" (exact truth where a scene has one), "exact" or "pipeline".
    Raises PredictionsError / ValueError / FileNotFoundError on bad input.
    """
    path = Path(predictions_path)
    if scene is not None and not valid_scene_name(scene):
        raise HistsceneError(f"scene name {scene!r}: must be [A-Za-z0-9._-] and not '.' or '..'")
    pred = load_predictions(path)
    scenes = [scene] if scene else pred.scenes
    if not scenes:
        raise PredictionsError(str(path), ['"predictions" is empty: nothing to score'])
    gts: dict[str, GroundTruth] = {}
    problems: list[str] = []
    for name in scenes:
        try:
            gts[name] = load_ground_truth(name, root=root, split=split, truth=truth)
        except ValueError as err:
            problems.append(str(err))
    if problems:
        raise PredictionsError(str(path), problems)
    index = {qid: i for i, qid in enumerate(pred.ids)}
    in_scope = [q.split("/", 1)[0] in gts for q in pred.ids]
    for qid, keep in zip(pred.ids, in_scope, strict=True):
        sc = qid.split("/", 1)[0]
        if keep and qid not in set_of(gts[sc]):
            close = difflib.get_close_matches(qid, gts[sc].ids, n=1, cutoff=0.6)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            problems.append(f"predictions[{qid!r}]: not a query of scene {sc!r} split {split!r}{hint}")
            if len(problems) > 25:
                break
    if problems:
        raise PredictionsError(str(path), problems)
    matched = sum(in_scope)
    if matched == 0:
        raise PredictionsError(
            str(path),
            [f"no entry matches a query of {', '.join(scenes)} (split {split!r}): nothing to score"],
        )

    circular_flag = pred.metadata.get(CIRCULAR_KEY) is True
    rows = []
    per_scene: dict[str, dict] = {}
    pooled_parts: dict[str, list] = {"t": [], "r": [], "st": [], "sr": []}
    warnings_out, other_warnings = [], []
    for name, gt in gts.items():
        res = _score_scene(pred, index, gt, thresholds)
        n = len(gt.ids)
        st = gt.sigma_center if gt.sigma_center is not None else np.full(n, np.nan)
        sr = gt.sigma_rotation_deg if gt.sigma_rotation_deg is not None else np.full(n, np.nan)
        s = metrics.score_errors(
            res["t"], res["r"], thresholds, sigma_t=gt.sigma_center, sigma_r_deg=gt.sigma_rotation_deg
        )
        s.update(res["counts"])
        s["dataset_version"] = gt.dataset_version
        s["metric"] = gt.metric
        s["translation_units"] = gt.units
        s["ground_truth"] = gt.path
        s["truth"] = gt.truth
        s["circular"] = circular_flag and gt.truth == "pipeline"
        s["sigma"] = _sigma_counts(gt)
        s["convention_check"] = res["guard"]
        if res["guard"]["warning"]:
            warnings_out.append(f"scene {name}: {res['guard']['warning']}")
        if s["circular"]:
            other_warnings.append(
                f"CIRCULAR: scene {name}: {pred.method!r} is the pipeline that made this ground truth "
                f"({gt.path}); its score against it measures agreement with itself, not accuracy "
                "(score it against an exact truth where one exists)"
            )
        per_scene[name] = s
        pooled_parts["r"].append(res["r"])
        pooled_parts["t"].append(res["t"] if gt.metric else np.full_like(res["t"], np.nan))
        pooled_parts["st"].append(st)
        pooled_parts["sr"].append(sr)
        rows.append(res["frame"])
    only = next(iter(per_scene.values()))
    if len(gts) == 1 and only["metric"]:  # the pooled queries are the scene's: the same numbers
        pooled = {k: only[k] for k in metrics.SCORE_KEYS}
    else:
        cat = {k: np.concatenate(v) for k, v in pooled_parts.items()}
        pooled = metrics.score_errors(
            cat["t"],
            cat["r"],
            thresholds,
            sigma_t=None if np.isnan(cat["st"]).all() else cat["st"],
            sigma_r_deg=None if np.isnan(cat["sr"]).all() else cat["sr"],
        )
    metric_scenes = [n for n, g in gts.items() if g.metric]
    pooled["translation_scenes"] = metric_scenes
    pooled["translation_units"] = "m" if metric_scenes else None
    if not metric_scenes:
        for k in ("mte", "median_te"):
            pooled[k] = None
        pooled["recall_translation"] = [None] * len(thresholds.translation_m)
        pooled["recall_joint"] = [None] * len(thresholds.joint_m_deg)
    for key in ("failed", "missing"):
        pooled[key] = sum(per_scene[n][key] for n in per_scene)
    pooled["truth"] = _one({per_scene[n]["truth"] for n in per_scene})
    pooled["circular"] = any(per_scene[n]["circular"] for n in per_scene)

    summary = {
        "format": SUMMARY_FORMAT,
        "evaluator_version": EVALUATOR_VERSION,
        "histscene_version": __version__,
        "method": pred.method,
        "metadata": pred.metadata,
        "predictions": {"file": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()},
        "split": split,
        "pose_convention": "cam_from_world, OpenCV axes, quaternion (w, x, y, z), scene ENU frame",
        "dataset_versions": {n: g.dataset_version for n, g in gts.items()},
        "truth": {
            n: {"kind": g.truth, "file": g.path, "what": TRUTH_NOTES[g.truth], "requested": truth}
            for n, g in gts.items()
        },
        "circular": pooled["circular"],
        "thresholds": thresholds.to_dict(),
        "recall_denominator": RECALL_DENOMINATOR,
        "pooling": POOLING,
        "counts": {
            "entries": len(pred.ids),
            "matched": matched,
            "ignored_other_scenes": len(pred.ids) - matched,
            "queries": int(sum(per_scene[n]["queries"] for n in per_scene)),
        },
        "convention_warnings": warnings_out,
        "warnings": other_warnings,
        "scenes": per_scene,
        "pooled": pooled,
        "per_query": PER_QUERY_FILE,
    }
    if out_dir is not None:
        _write_outputs(Path(out_dir), summary, rows)
    return summary


def _write_outputs(out: Path, summary: dict, rows: list[pd.DataFrame]) -> None:
    """per_query.csv, then summary.json (strict JSON), each atomically. ValueError if the folder is unusable."""
    try:
        with atomic_path(out / PER_QUERY_FILE) as tmp:
            pd.concat(rows, ignore_index=True).to_csv(tmp, index=False, float_format="%.6g")
        write_json_strict(out / SUMMARY_FILE, summary)
    except OSError as err:
        raise HistsceneError(f"{out}: cannot write the evaluation outputs there ({err.strerror or err})") from None


def _one(values: set) -> str:
    return next(iter(values)) if len(values) == 1 else "mixed"


def _sigma_counts(gt: GroundTruth) -> dict:
    """How many queries carry each σ and each tier (the judging rule: thresholds.judging)."""

    def n(a):
        return 0 if a is None else int((~np.isnan(a)).sum())

    out = {"queries_with_sigma_center": n(gt.sigma_center), "queries_with_sigma_rotation": n(gt.sigma_rotation_deg)}
    if gt.tiers is not None:
        out["tiers"] = {t: gt.tiers.count(t) for t in sorted({t or "none" for t in gt.tiers} - {"none"})}
        out["tiers"]["none"] = gt.tiers.count(None)
    return out


def set_of(gt: GroundTruth) -> set[str]:
    """The query ids of a ground truth as a set (cached on the object)."""
    cached = gt.__dict__.get("_id_set")
    if cached is None:
        cached = set(gt.ids)
        object.__setattr__(gt, "_id_set", cached)
    return cached


def _score_scene(pred: Predictions, index: dict[str, int], gt: GroundTruth, th: Thresholds) -> dict:
    n = len(gt.ids)
    rows = np.array([index.get(q, -1) for q in gt.ids], int)
    present = rows >= 0
    safe = np.where(present, rows, 0)
    failed = present & (pred.failed[safe] if len(pred.ids) else np.zeros(n, bool))
    localised = present & ~failed
    t_err = np.full(n, np.nan)
    r_err = np.full(n, np.nan)
    li = rows[localised]
    r_pred, t_pred = pred.rotations[li], pred.translations[li]
    c_gt = gt.centres
    if len(li):
        t_err[localised] = metrics.translation_errors(c_gt[localised], metrics.camera_centres(r_pred, t_pred))
        r_err[localised] = metrics.rotation_errors_deg(gt.rotations[localised], r_pred)
    status = np.where(localised, "localised", np.where(failed, "failed", "missing"))
    frame = pd.DataFrame(
        {
            "query_id": gt.ids,
            "scene": gt.scene,
            "status": status,
            "translation_error": t_err,
            "rotation_error_deg": r_err,
        }
    )
    for k in EXTRAS:
        frame[k] = np.where(present, pred.extras[k][safe], np.nan) if len(pred.ids) else np.nan
    frame["reason"] = [pred.reasons[i] if i >= 0 else None for i in rows]
    frame["translation_units"] = gt.units
    frame["truth"] = gt.truth
    if gt.sigma_center is not None or gt.sigma_rotation_deg is not None or gt.tiers is not None:
        none = np.full(n, np.nan)
        sc = gt.sigma_center if gt.sigma_center is not None else none
        sr = gt.sigma_rotation_deg if gt.sigma_rotation_deg is not None else none
        frame["tier"] = gt.tiers if gt.tiers is not None else None
        frame["sigma_center"] = sc
        frame["sigma_rotation_deg"] = sr
        frame["judged_from_translation"] = th.sigma_k * sc  # the smallest translation threshold that judges it
        frame["judged_from_rotation_deg"] = th.sigma_k * sr
    guard = convention_check(
        gt.rotations[localised],
        c_gt[localised],
        r_pred,
        t_pred,
        pred.raw_qvec[li] if len(li) else np.zeros((0, 4)),
    )
    counts = {"failed": int(failed.sum()), "missing": int((~present).sum())}
    return {"t": t_err, "r": r_err, "frame": frame, "guard": guard, "counts": counts}


def convention_check(
    r_gt: np.ndarray, c_gt: np.ndarray, r_pred: np.ndarray, t_pred: np.ndarray, raw_q: np.ndarray
) -> dict:
    """Compare the submitted poses with the truth under alternative readings, without changing any score.

    r_gt (N, 3, 3), c_gt (N, 3): truth rotations and centres of the localised queries; r_pred, t_pred:
    their submitted cam_from_world; raw_q (N, 4): quaternions as submitted (NaN rows for matrices).
    Returns the median errors of each reading and a warning when one fits far better.
    """
    readings: dict[str, tuple[np.ndarray, np.ndarray]] = {"as submitted": (r_pred, t_pred)}
    # a world_from_cam pose submitted as cam_from_world: its inverse has R^T and centre t
    readings["inverted (camera-to-world submitted)"] = (np.swapaxes(r_pred, -1, -2), None)
    has_q = ~np.isnan(raw_q).any(axis=-1) if len(raw_q) else np.zeros(0, bool)
    if has_q.any():
        r_re = r_pred.copy()
        r_re[has_q] = quat_wxyz_to_matrix(raw_q[has_q][:, [3, 0, 1, 2]])  # (x, y, z, w) -> (w, x, y, z)
        readings["quaternion read as (x, y, z, w)"] = (r_re, t_pred)
        readings["quaternion (x, y, z, w) and inverted"] = (np.swapaxes(r_re, -1, -2), None)
    med: dict[str, dict] = {}
    for name, (r, t) in readings.items():
        centres = t_pred if t is None else metrics.camera_centres(r, t)
        med[name] = {
            "median_translation_error": _med(metrics.translation_errors(c_gt, centres)),
            "median_rotation_error_deg": _med(metrics.rotation_errors_deg(r_gt, r)),
        }
    base = med["as submitted"]
    better = []
    if len(r_gt) >= CONVENTION_MIN_QUERIES:
        for name, m in med.items():
            if name == "as submitted" or base["median_rotation_error_deg"] is None:
                continue
            bt, br = base["median_translation_error"], base["median_rotation_error_deg"]
            at, ar = m["median_translation_error"], m["median_rotation_error_deg"]
            no_worse = at <= bt and ar <= br
            rot_gain = ar <= CONVENTION_RATIO * br and br - ar >= CONVENTION_MIN_GAIN_DEG
            t_gain = at <= CONVENTION_RATIO * bt and bt > 0
            if no_worse and (rot_gain or t_gain):
                better.append((ar, at, name))
    warning = None
    if better:
        ar, at, name = min(better)
        warning = (
            f"CONVENTION WARNING: the poses fit the ground truth far better read as '{name}' (median "
            f"rotation error {ar:.2f} deg, translation error {at:.3g}) than as submitted (median "
            f"{base['median_rotation_error_deg']:.2f} deg, {base['median_translation_error']:.3g}). "
            "Scores below are for the poses AS SUBMITTED; the format is cam_from_world, quaternion (w, x, y, z)."
        )
    return {"queries": int(len(r_gt)), "readings": med, "warning": warning}


def _med(x: np.ndarray) -> float | None:
    return None if len(x) == 0 else float(np.median(x))
