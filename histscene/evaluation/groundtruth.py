"""Reading the evaluator ground truth ``gt/<split>.json`` (format: docs/CONTRACTS.md).

Which truth scores a split: the *pipeline* ground truth ``gt/<split>.json`` (poses the build registered),
or, where the scene has one, the *exact* truth ``gt/<split>-exact.json`` (only the demo: its true poses,
written by the audit stage). ``truth="auto"`` takes the exact one when it exists.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from histscene.errors import HistsceneError
from histscene.evaluation.predictions import plain_numbers
from histscene.geometry import quat_wxyz_to_matrix
from histscene.layout import SceneLayout

GT_FORMAT = "histscene-gt/1"
TIERS = ("exact", "coarse")  # registration tiers a query may carry (docs/REGISTRATION.md)
# the per-query σ fields: name -> unit (translation units: metres in a metric scene)
SIGMA_FIELDS = {"sigma_center_m": "metres (model units in a non-metric scene)", "sigma_rotation_deg": "degrees"}
TRUTHS = ("auto", "exact", "pipeline")  # --truth choices
EXACT_SUFFIX = "-exact"  # gt/<split>-exact.json holds the exact truth of <split>
MAX_LISTED = 10  # a bad ground truth lists this many problems


@dataclass(frozen=True)
class GroundTruth:
    """One scene's reference poses for one split; arrays aligned with ``ids`` (sorted)."""

    scene: str
    split: str
    dataset_version: str | None
    metric: bool
    units: str  # "m", or "model units" for a non-metric scene
    ids: list[str]  # "<scene>/<image id>"
    rotations: np.ndarray  # (N, 3, 3) cam_from_world, ENU
    translations: np.ndarray  # (N, 3)
    path: str
    truth: str = "pipeline"  # "exact" (the demo's true poses) or "pipeline" (the build's registered poses)
    sigma_center: np.ndarray | None = None  # (N,) centre σ, translation units; NaN where absent; None: none has one
    sigma_rotation_deg: np.ndarray | None = None  # (N,) rotation σ, degrees; NaN where absent; None: none has one
    tiers: list[str | None] | None = None  # per query "exact" | "coarse" | None; None: no query has a tier

    @property
    def centres(self) -> np.ndarray:
        """(N, 3) camera centres -R^T t."""
        return -np.einsum("nji,nj->ni", self.rotations, self.translations)


def truth_path(layout: SceneLayout, split: str, truth: str = "auto") -> tuple[Path, str]:
    """The ground-truth file that scores ``split`` and its kind ("exact" | "pipeline"). ValueError if absent."""
    if truth not in TRUTHS:
        raise HistsceneError(f"unknown truth {truth!r}; choose from {', '.join(TRUTHS)}")
    if split.endswith(EXACT_SUFFIX):  # an exact split named directly
        if truth == "pipeline":
            raise HistsceneError(f"split {split!r} is an exact truth; --truth pipeline scores split {split[:-6]!r}")
        return layout.ground_truth(split), "exact"
    exact = layout.ground_truth(split + EXACT_SUFFIX)
    if truth == "exact" and not exact.is_file():
        raise HistsceneError(
            f"scene {layout.name!r} has no exact truth for split {split!r} ({exact}); only the demo has one "
            "(written by the audit stage); use --truth pipeline"
        )
    if truth in ("exact", "auto") and exact.is_file():
        return exact, "exact"
    return layout.ground_truth(split), "pipeline"


def load_ground_truth(
    scene: str, *, root: str | os.PathLike | None = None, split: str = "test", truth: str = "auto"
) -> GroundTruth:
    """The reference poses of ``scene`` (a folder under ``root``) for ``split``. ValueError on unknown or bad input.

    truth: "auto" (the exact truth where the scene has one, else the pipeline's), "exact" or "pipeline".
    """
    layout = SceneLayout.of(scene, root)
    if not layout.dir.is_dir():
        raise HistsceneError(f"unknown scene {scene!r}: no scene folder {layout.dir} (set --root)")
    path, kind = truth_path(layout, split, truth)
    if not path.is_file():
        raise HistsceneError(f"scene {scene!r} has no ground truth for split {split!r} ({path}); build it first")
    doc = _read(path)
    queries = doc.get("queries")
    if not isinstance(queries, dict):
        raise HistsceneError(f"{path}: field 'queries' must be an object keyed by '<scene>/<image id>'")
    ids = sorted(queries)
    if kind == "exact" and not split.endswith(EXACT_SUFFIX):
        _same_queries(path, ids, layout.ground_truth(split))
    problems: list[str] = []
    poses, sigma, tiers = _fast(ids, queries, scene)
    bad = ~np.isfinite(poses).all(axis=1)
    for name in SIGMA_FIELDS:
        bad |= ~(np.isnan(sigma[name]) | (sigma[name] >= 0) & np.isfinite(sigma[name]))
    norm = np.linalg.norm(poses[:, :4], axis=1)
    bad |= ~((norm > 0.5) & (norm < 2.0))
    for i in np.flatnonzero(bad)[: 4 * MAX_LISTED]:  # name the problems of the rows the fast checks refused
        _query(ids[i], queries[ids[i]], scene, i, poses, sigma, tiers, problems)
    if problems:
        raise HistsceneError(f"{path}: bad ground truth:\n" + "\n".join(f"  - {p}" for p in problems[:MAX_LISTED]))
    metric = bool(doc.get("metric", False))
    q = poses[:, :4]
    return GroundTruth(
        scene=scene,
        split=split,
        dataset_version=doc.get("dataset_version"),
        metric=metric,
        units="m" if metric else "model units",
        ids=ids,
        rotations=quat_wxyz_to_matrix(q) if len(q) else np.zeros((0, 3, 3)),
        translations=poses[:, 4:],
        path=str(path),
        truth=kind,
        sigma_center=sigma["sigma_center_m"] if not np.isnan(sigma["sigma_center_m"]).all() else None,
        sigma_rotation_deg=sigma["sigma_rotation_deg"] if not np.isnan(sigma["sigma_rotation_deg"]).all() else None,
        tiers=tiers if any(t is not None for t in tiers) else None,
    )


def _read(path: Path) -> dict:
    try:
        doc = json.loads(path.read_bytes())
    except json.JSONDecodeError as err:
        raise HistsceneError(f"{path}: ground truth is not valid JSON ({err})") from None
    except (ValueError, RecursionError) as err:  # e.g. an integer of more than 4300 digits
        raise HistsceneError(f"{path}: ground truth is not readable JSON ({err})") from None
    if not isinstance(doc, dict) or doc.get("format") != GT_FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise HistsceneError(f"{path}: ground truth format {got!r}, expected {GT_FORMAT!r}")
    return doc


def _same_queries(exact: Path, ids: list[str], pipeline: Path) -> None:
    """The exact truth must cover the pipeline split's queries exactly (else it is stale)."""
    if not pipeline.is_file():
        return
    other = sorted(_read(pipeline).get("queries") or {})
    if other != ids:
        raise HistsceneError(
            f"{exact}: exact truth is stale: its {len(ids)} queries differ from the {len(other)} of {pipeline} "
            "(rerun the audit stage, or score with --truth pipeline)"
        )


def _fast(ids: list[str], queries: dict, scene: str) -> tuple[np.ndarray, dict[str, np.ndarray], list]:
    """Poses (N, 7: qvec_wxyz, tvec), σ per field (N,) and tiers of well-typed queries; NaN rows elsewhere.

    Only types are checked per query; the numbers are checked vectorised by the caller, which names the
    problems of refused rows through :func:`_query`.
    """
    n = len(ids)
    poses = np.full((n, 7), np.nan)
    sigma = {f: np.full(n, np.nan) for f in SIGMA_FIELDS}
    tiers: list[str | None] = [None] * n
    rows, values = [], []
    prefix = f"{scene}/"
    for i, qid in enumerate(ids):
        e = queries[qid]
        if not (
            qid.startswith(prefix)
            and type(e) is dict
            and plain_numbers(e.get("qvec_wxyz"), 4)
            and plain_numbers(e.get("tvec"), 3)
        ):
            continue
        if "sigma_center_m" in e or "sigma_rotation_deg" in e or "tier" in e:  # absent σ is NaN below;
            # a NaN (or anything but a finite number) given is an error, which _query names
            if not all(_finite(e[f]) for f in SIGMA_FIELDS if f in e) or "tier" in e and e["tier"] not in TIERS:
                continue
            tiers[i] = e.get("tier")
        rows.append(i)
        values.append(
            [*e["qvec_wxyz"], *e["tvec"], e.get("sigma_center_m", math.nan), e.get("sigma_rotation_deg", math.nan)]
        )
    try:
        v = np.array(values, float).reshape(-1, 7 + len(SIGMA_FIELDS))
    except OverflowError:  # an integer beyond a float: every row goes to the checks that name it
        return poses, sigma, [None] * n
    poses[rows] = v[:, :7]
    for k, f in enumerate(SIGMA_FIELDS):
        sigma[f][rows] = v[:, 7 + k]
    return poses, sigma, tiers


def _query(qid, entry, scene: str, i: int, poses, sigma, tiers, problems: list[str]) -> None:
    """Check one query of the ground truth and fill row ``i``; append problems (query and field named)."""
    where = f"query {qid!r}"
    if not qid.startswith(f"{scene}/"):
        problems.append(f"{where}: not keyed '<scene>/<image id>' for scene {scene!r}")
        return
    if not isinstance(entry, dict):
        problems.append(f"{where}: expected an object with qvec_wxyz and tvec")
        return
    for k, (name, n) in enumerate((("qvec_wxyz", 4), ("tvec", 3))):
        v = entry.get(name)
        if not (isinstance(v, list) and len(v) == n and all(_finite(x) for x in v)):
            problems.append(f"{where}: field {name!r}: must be {n} finite numbers, got {_short(v)}")
            return
        poses[i, 4 * k : 4 * k + n] = v
    if not 0.5 < math.sqrt(sum(x * x for x in entry["qvec_wxyz"])) < 2.0:
        problems.append(f"{where}: field 'qvec_wxyz': not a unit quaternion (w, x, y, z)")
    for name, unit in SIGMA_FIELDS.items():
        if name in entry:  # absent: judged at every threshold (the documented default)
            v = entry[name]
            if not (_finite(v) and v >= 0):
                problems.append(f"{where}: field {name!r}: must be a finite number >= 0 ({unit}), got {_short(v)}")
            else:
                sigma[name][i] = v
    if "tier" in entry:
        if entry["tier"] not in TIERS:
            problems.append(f"{where}: field 'tier': {_short(entry['tier'])} is not a tier ({' | '.join(TIERS)})")
        else:
            tiers[i] = entry["tier"]


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and abs(v) < 1e300 and math.isfinite(v)


def _short(v) -> str:
    return repr(v)[:60]
