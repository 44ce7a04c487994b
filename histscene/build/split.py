"""Stage *split*: test / train / targets, the evaluator's ground truth, and the Table 1 stats row.

- test = historic images with a validated pose: the images accepted in review when a decisions file exists
  (``histscene validate-poses`` / ``histscene review``), otherwise every registered image — and the files say
  which rule was used; poses of both registration tiers (``exact``, ``coarse``) are test queries, each with its
  calibrated σ and tier in ``gt/test.json`` (the evaluator judges a query only at thresholds ≥ k·σ);
- train = the other historic images (unpaired samples for domain adaptation);
- targets = the contemporary images kept by the target filter when it has run, otherwise all of them.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math

import pandas as pd

from histscene.build.align import read_alignment
from histscene.build.ingest import read_manifest
from histscene.build.register import POSE_CONVENTION, TIERS, read_registration
from histscene.config import SceneConfig
from histscene.layout import SceneLayout, write_json

log = logging.getLogger("histscene.split")


def _accepted_ids(layout: SceneLayout) -> list[str] | None:
    try:
        from histscene.review import accepted_ids
    except ImportError:
        return None
    return accepted_ids(layout)


def _sigma_fields(row) -> dict:
    """A query's ``sigma_center_m``, ``sigma_rotation_deg`` and ``tier`` from its registration-table row.

    Only finite σ are written (a table from before the calibrated σ has none: the query is then judged at every
    threshold, docs/EVALUATION.md); a tier is written only with both of its σ.
    """
    out = {}
    for key in ("sigma_center_m", "sigma_rotation_deg"):
        v = getattr(row, key, None)
        if v is not None and math.isfinite(float(v)) and float(v) >= 0:
            out[key] = float(v)
    tier = getattr(row, "tier", None)
    if tier in TIERS and len(out) == 2:
        out["tier"] = tier
    return out


def _targets(layout: SceneLayout, contemporary: pd.DataFrame) -> tuple[list[str], str]:
    if layout.targets.exists():
        sel = pd.read_parquet(layout.targets)
        used = sorted(set(sel["embedder_used"].astype(str))) if "embedder_used" in sel else ["?"]
        fallback = bool(sel["fallback"].any()) if "fallback" in sel else False
        how = f"filtered by {', '.join(used)}" + (" (offline fallback for CLIP)" if fallback else "")
        return sorted(sel.loc[sel["kept"], "image_id"]), how + " (see targets/report.json)"
    return sorted(contemporary["image_id"]), "all contemporary images (target filter not run)"


def run(*, scene: SceneConfig, layout: SceneLayout, overwrite: bool = False) -> dict:
    historic = read_manifest(layout, "historic")
    contemporary = read_manifest(layout, "contemporary")
    reg = read_registration(layout)
    alignment = read_alignment(layout)
    registered = reg[reg["status"] == "registered"]
    accepted = _accepted_ids(layout)
    if accepted is None:
        test = sorted(registered["image_id"])
        how_test = "registered (not yet pose-validated: every registered pose counts as validated)"
    else:
        unknown = sorted(set(accepted) - set(registered["image_id"]))
        if unknown:
            log.warning(f"split: accepted image(s) without a registered pose are left out of test: {unknown[:5]}")
        test = sorted(set(accepted) & set(registered["image_id"]))
        from histscene.review.decisions import summary as decision_counts

        counts = decision_counts(layout)
        how_test = (
            f"accepted in review (validation/decisions.json: {counts.get('accept_by_person', 0)} accepted by a "
            f"person, {counts.get('accept_by_prescreen', 0)} proposed by the automatic pre-screen and not yet "
            f"reviewed; {counts.get('reject_by_person', 0) + counts.get('reject_by_prescreen', 0)} rejected)"
        )
    train = sorted(set(historic["image_id"]) - set(test))
    targets, how_targets = _targets(layout, contemporary)

    metric = bool(alignment["metric"])
    queries, tiers = {}, {}
    for r in registered[registered["image_id"].isin(test)].itertuples():
        query = {
            "qvec_wxyz": [r.qw, r.qx, r.qy, r.qz],
            "tvec": [r.tx, r.ty, r.tz],
            "camera": {"model": r.camera_model, "width": int(r.width), "height": int(r.height),
                       "params": json.loads(r.params)},
        }  # fmt: skip
        query.update(_sigma_fields(r))
        queries[f"{scene.name}/{r.image_id}"] = query
        tiers[r.image_id] = query.get("tier")
    version = hashlib.sha256(json.dumps(queries, sort_keys=True).encode()).hexdigest()[:12]
    gt = {
        "format": "histscene-gt/1",
        "scene": scene.name,
        "dataset_version": f"{scene.name}-{version}",
        "split": "test",
        "frame": "ENU" if metric else "model",
        "metric": metric,
        "units": "m" if metric else "model units",
        "pose_convention": POSE_CONVENTION,
        "how": how_test,
        "queries": queries,
    }
    write_json(layout.ground_truth("test"), gt)
    write_json(
        layout.splits,
        {
            "format": "histscene-splits/1",
            "scene": scene.name,
            "dataset_version": gt["dataset_version"],
            "test": test,
            "train": train,
            "targets": targets,
            "test_tiers": {i: tiers.get(i) for i in test},
            "how": {"test": how_test, "train": "historic images not in test", "targets": how_targets},
        },
    )
    stats = {
        "scene": scene.name,
        "title": scene.title or scene.name,
        "contemporary": len(contemporary),
        "historic": len(historic),
        "test": len(test),
        "train": len(train),
        "targets": len(targets),
        "test_by_tier": {t: sum(v == t for v in tiers.values()) for t in TIERS}
        | {"none": sum(v is None for v in tiers.values())},
        "metric": metric,
        "test_rule": how_test,
    }
    write_json(layout.stats, stats)
    log.info(
        f"split: test {len(test)} ({how_test.split(' (')[0]}), train {len(train)}, targets {len(targets)}"
        + ("" if metric else "  [non-metric scene: poses in model units]")
    )
    return stats
