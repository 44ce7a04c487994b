"""SIFT vs learned features (ALIKED + LightGlue) on built scene folders: model, registration, refusal reasons.

Usage (each DIR a scene folder after ``reconstruct``, ``align`` and ``register``; e.g. one built as usual and a
copy rebuilt with ``histscene build SCENE --root COPY --only reconstruct align register --overwrite --features
aliked-lightglue``; the weights from ``histscene weights``)::

    python benchmark/bench_learned.py --tag montbenon sift=/tmp/a/montbenon learned=/tmp/b/montbenon

Per scene: the model (registered frames, points, reprojection error, the learned matching's pairs and times),
the GPS alignment (inliers, horizontal residual in metres, ENU), and the register stage: registered / refused /
failed, the features that ran and how the matches were lifted to 3-D, median PnP inliers and RMSE of the
registered and of the refused poses, and how often each acceptance-rule reason refused a pose. On a scene with
exact truth (the demo) the audit's errors (ENU, degrees and metres) and false registrations are added. Writes
``benchmark/results/registration_learned_<tag>.json``.
"""

from __future__ import annotations

import argparse
import json
import re
from collections import Counter
from pathlib import Path

import numpy as np

from histscene.layout import SceneLayout, read_json, write_json

RESULTS = Path(__file__).parent / "results"


def reasons(records: list[dict]) -> dict[str, int]:
    """How often each acceptance-rule reason appears among refused poses (numbers stripped)."""
    out: Counter = Counter()
    for r in records:
        text = r.get("failure_reason") or ""
        if not text.startswith("refused by the acceptance rule: "):
            continue
        for part in text.split(": ", 1)[1].split("; "):
            key = re.sub(r"[-\d.]+", "#", part.split(":")[0]).strip()
            out[key] += 1
    return dict(out.most_common())


def summarise(scene_dir: Path) -> dict:
    layout = SceneLayout(scene_dir)
    recon = read_json(layout.reconstruct_report)
    align = read_json(layout.alignment)
    records = [json.loads(p.read_text()) for p in sorted(layout.registration_work.glob("*.json"))]
    reg = [r for r in records if r["status"] == "registered"]
    ref = [r for r in records if r["status"] == "refused"]

    def med(rs, key):
        vals = [r[key] for r in rs if r.get(key) is not None and np.isfinite(r[key])]
        return float(np.median(vals)) if vals else None

    out = {
        "model": {
            "features": recon.get("features", "sift"),
            "images": recon["images"],
            "registered": recon["registered"],
            "points3D": recon["points3D"],
            "mean_reprojection_error_px": recon["mean_reprojection_error_px"],
            "learned_matching": {k: v for k, v in (recon.get("learned_matching") or {}).items() if k != "weights"},
            "seconds": recon.get("seconds"),
        },
        "alignment_enu": {
            "metric": align.get("metric"),
            "inliers": align.get("inliers"),
            "of": align.get("registered_images"),
            "residual_horizontal_m": align.get("residual_horizontal_m"),
        },
        "register": {
            "historic": len(records),
            "registered": len(reg),
            "refused": len(ref),
            "failed": len(records) - len(reg) - len(ref),
            "methods": dict(Counter(r.get("provenance", {}).get("method", "?") for r in records)),
            "lifted_by": dict(Counter(r.get("lifted_by", "SIFT tracks") for r in records)),
            "median_inliers_registered": med(reg, "num_inliers"),
            "median_inliers_refused": med(ref, "num_inliers"),
            "median_rmse_px_registered": med(reg, "reproj_rmse_px"),
            "median_rmse_px_refused": med(ref, "reproj_rmse_px"),
            "photos_with_30_or_more_inliers": sum(1 for r in records if (r.get("num_inliers") or 0) >= 30),
            "max_inliers": max((r.get("num_inliers") or 0 for r in records), default=0),
            "refusal_reasons": reasons(records),
            "seconds_per_photo_median": med(records, "seconds"),
        },
    }
    if layout.audit.exists():
        audit = read_json(layout.audit)
        h = audit["historic"]
        out["audit_vs_truth"] = {
            "registered_pct_of_seeing": h["registered_pct_of_seeing"],
            "errors_enu": h["errors_enu"],
            "errors_after_best_sim3": h.get("errors_after_best_sim3"),
            "false_registrations": h["false_registrations"],
            "by_kind": h.get("by_kind"),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tag", required=True, help="results file suffix")
    ap.add_argument("scenes", nargs="+", metavar="LABEL=DIR")
    args = ap.parse_args()
    results = {}
    for item in args.scenes:
        label, _, path = item.partition("=")
        results[label] = summarise(Path(path))
        r = results[label]["register"]
        print(f"{label}: model {results[label]['model']['registered']}/{results[label]['model']['images']} frames, "
              f"historic {r['registered']}/{r['historic']} registered, {r['refused']} refused "
              f"(max {r['max_inliers']} inliers)")  # fmt: skip
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / f"registration_learned_{args.tag}.json"
    write_json(out, results)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
