"""Run a few Table 2 rows on a built scene with its neural scene and score them (exact truth on the demo):

    nice -n 5 python benchmark/bench_pixel_rows.py --scene demo-tiny --root ROOT [--rows no_adaptation ...]
        [--localiser tiny] [--translator cpu] [--inerf cpu]
    python benchmark/bench_pixel_rows.py --scene demo --root ROOT --rows no_adaptation histrenerf \
        --localiser cpu --translator cpu --out benchmark/results/histrenerf_demo_cpu.json

Each row through ``baselines.registry.run_baseline`` (predictions under ``<scene>/predictions/``) and
``histscene.evaluation.evaluate``; writes MTE, MAE, recalls with bootstrap intervals, the iNeRF summary (how
many refinements lowered the grey loss, median move) and wall times to
benchmark/results/pixel_rows_<scene>.json, with the load average (a shared machine: not speed figures).
``--translator`` is the translation preset of the pixel rows and the token CycleGAN's preset of the
``histrenerf`` rows. With ``no_adaptation`` among the rows, every other row also gets its gain over it: the
relative fall of MTE and MAE, ``1 - row / no_adaptation``, over the queries both localised, with a paired
bootstrap interval (queries resampled, seeded) and whether that interval excludes 0. ``--reuse`` scores the
predictions a row already has (``histscene baseline publish`` writes them in the same place) when their metadata
names the same presets, instead of running the row again.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", required=True)
    ap.add_argument("--root")
    ap.add_argument("--rows", nargs="+", default=["no_adaptation", "no_adaptation+inerf", "cut", "cut+inerf"])
    ap.add_argument("--localiser", default="tiny", help="localiser preset")
    ap.add_argument("--translator", default="cpu", help="translation preset")
    ap.add_argument("--inerf", default="cpu", help="iNeRF preset")
    ap.add_argument("--backbone", default="classical-patch", help="patch backbone of the localiser (and adaptation)")
    ap.add_argument("--min-images", type=int, help="the translator's min_images (a scene smaller than the preset)")
    ap.add_argument(
        "--cyclegan", nargs="+", default=[], metavar="FIELD=VALUE",
        help="token CycleGAN fields replaced in the histrenerf rows (e.g. r1_gamma=10); the rows are then named "
        "<row>-<field><value>",
    )  # fmt: skip
    ap.add_argument(
        "--reuse", action="store_true",
        help="score a row's existing predictions (e.g. from `histscene baseline publish`) instead of running it again "
        "when they were made with the same presets; its wall_s is then null",
    )  # fmt: skip
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    overrides = {}
    for item in args.cyclegan:
        key, _, value = item.partition("=")
        overrides[key] = json.loads(value)
    suffix = "".join(f"-{k}{v}" for k, v in overrides.items())
    from histscene.layout import SceneLayout, write_json

    layout = SceneLayout.of(args.scene, args.root)
    rows = {}
    load0 = os.getloadavg()[0]
    for row in args.rows:
        own = suffix if row.startswith("histrenerf") else ""  # the overrides apply to the histrenerf rows only
        name = row + own
        rows[name] = run_row(layout, row, localiser=args.localiser, translator=args.translator, inerf=args.inerf,
                             min_images=args.min_images, backbone=args.backbone,
                             cyclegan_overrides=overrides if own else None, suffix=own,
                             reuse=args.reuse)  # fmt: skip
        print(name, rows[name], flush=True)
    tag = backbone_tag(args.backbone)
    gains = {n: paired_gain(layout.dir / "eval" / f"no_adaptation{tag}", layout.dir / "eval" / f"{n}{tag}")
             for n in rows if "no_adaptation" in rows and n != "no_adaptation"}  # fmt: skip
    results = {
        "what": f"Table 2 rows on {args.scene} (localiser {args.localiser}, translator {args.translator}, "
        f"iNeRF {args.inerf}); MTE metres, MAE degrees, 95 % bootstrap intervals",
        "backbone": args.backbone,
        "rows": rows,
        "gain_over_no_adaptation": gains,
        "load_average_1min": {"start": round(load0, 2), "end": round(os.getloadavg()[0], 2)},
    }
    out = args.out or RESULTS / f"pixel_rows_{args.scene}.json"
    write_json(out, results)
    print(f"wrote {out}")


def backbone_tag(backbone: str) -> str:
    """The suffix of a row's predictions and scores for a backbone other than the baselines' default."""
    from baselines.registry import DEFAULT_BACKBONE

    return "" if backbone == DEFAULT_BACKBONE else f"@{backbone}"


def run_row(
    layout, name: str, *, localiser: str, translator: str, inerf: str = "cpu", min_images=None,
    backbone: str = "classical-patch", cyclegan_overrides: dict | None = None, suffix: str = "", reuse: bool = False,
) -> dict:  # fmt: skip
    """One row through ``baselines.registry.run_baseline`` and ``histscene.evaluation.evaluate`` (predictions in
    ``<scene>/predictions/<row>[@<backbone>].json``, scores in ``<scene>/eval/<row>[@<backbone>]/``): MTE (m),
    MAE (°), recalls, bootstrap intervals, the translator and iNeRF records."""
    from baselines.registry import run_baseline
    from histscene.evaluation import evaluate

    kw = {"preset": localiser, "backbone": backbone}
    if name.startswith("histrenerf"):
        kw["cyclegan_preset"] = translator
        if cyclegan_overrides:
            kw["cyclegan_overrides"] = cyclegan_overrides
    elif not name.startswith("no_adaptation"):
        kw["translator_preset"] = translator
        if min_images is not None:
            kw["translator_overrides"] = {"min_images": min_images}
    if name.endswith("+inerf"):
        kw["inerf_preset"] = inerf
    t0 = time.perf_counter()
    tag = backbone_tag(backbone)
    out = layout.dir / "predictions" / f"{name}{suffix}{tag}.json"
    reused = reuse and out.exists() and _same_presets(out, localiser, translator, inerf, name)
    if not reused:
        run_baseline(name, layout, out=out, label=out.stem, **kw)
    s = evaluate(out, root=layout.dir.parent, out_dir=layout.dir / "eval" / f"{name}{suffix}{tag}")["scenes"][
        layout.name
    ]
    meta = json.loads(out.read_text())["metadata"]
    return {
        "wall_s": None if reused else round(time.perf_counter() - t0, 1),
        "reused_predictions": reused,
        "queries": s["queries"],
        "localised": s["localised"],
        "mte_m": s["mte"],
        "mae_deg": s["mae_deg"],
        "ci95": {"mte_m": s["ci95"]["mte"], "mae_deg": s["ci95"]["mae_deg"]},
        "recall_rotation": s["recall_rotation"],
        "recall_translation": s["recall_translation"],
        "truth": s["truth"],
        "translator": meta.get("translator"),
        "token_cyclegan": meta.get("token_cyclegan"),
        "localiser": {k: meta.get(k) for k in ("localiser_preset", "localiser_status", "lambda_m", "train_frames")},
        "runtime_s_per_query": _runtimes(out),
        "inerf": {k: v for k, v in meta.get("inerf", {}).items() if k != "per_query"} or None,
        "inerf_seconds_per_query": [r.get("seconds") for r in meta.get("inerf", {}).get("per_query", {}).values()],
    }


def _same_presets(predictions: Path, localiser: str, translator: str, inerf: str, name: str) -> bool:
    """Whether an existing predictions file of row ``name`` was made with these presets (its metadata)."""
    meta = json.loads(predictions.read_text())["metadata"]
    made = meta.get("translator") or meta.get("token_cyclegan") or meta.get("resampled") or {}
    return (
        meta.get("localiser_preset") == localiser
        and (name.startswith("no_adaptation") or made.get("preset") == translator)
        and (not name.endswith("+inerf") or meta.get("inerf", {}).get("preset") == inerf)
    )


def _runtimes(predictions: Path) -> dict | None:
    """Median and max of the predictions' ``runtime_s`` (seconds per query)."""
    import numpy as np

    data = json.loads(Path(predictions).read_text())
    items = data.get("predictions", [])
    values = [p["runtime_s"] for p in (items.values() if isinstance(items, dict) else items)
              if isinstance(p, dict) and isinstance(p.get("runtime_s"), int | float)]  # fmt: skip
    if not values:
        return None
    return {"median": float(np.median(values)), "max": float(np.max(values)), "n": len(values)}


def paired_gain(base_dir: Path, row_dir: Path, *, samples: int = 2000, seed: int = 0) -> dict:
    """A row's relative gain over the base row, ``1 - mean(row) / mean(base)`` for the centre error (MTE, m) and
    the rotation error (MAE, °), over the queries both localised, with a paired 95 % bootstrap interval."""
    import numpy as np
    import pandas as pd

    base = pd.read_csv(base_dir / "per_query.csv").set_index("query_id")
    row = pd.read_csv(row_dir / "per_query.csv").set_index("query_id")
    both = base.index[(base.status == "localised")].intersection(row.index[row.status == "localised"])
    out: dict = {"queries_both_localised": len(both), "bootstrap_samples": samples, "seed": seed}
    if len(both) < 2:
        return out
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(both), (samples, len(both)))
    for key, col in (("mte", "translation_error"), ("mae", "rotation_error_deg")):
        b, r = base.loc[both, col].to_numpy(float), row.loc[both, col].to_numpy(float)
        gain = 1.0 - r.mean() / b.mean()
        boot = 1.0 - r[idx].mean(1) / b[idx].mean(1)
        lo, hi = np.percentile(boot, [2.5, 97.5])
        out[key] = {
            "base_mean": float(b.mean()), "row_mean": float(r.mean()), "gain": float(gain),
            "ci95": [float(lo), float(hi)], "interval_excludes_0": bool(lo > 0 or hi < 0),
            "base_median": float(np.median(b)), "row_median": float(np.median(r)),
        }  # fmt: skip
    return out


if __name__ == "__main__":
    main()
