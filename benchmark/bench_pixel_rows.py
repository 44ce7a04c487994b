"""Run a few Table 2 rows on a built scene with its neural scene and score them (exact truth on the demo):

    nice -n 5 python benchmark/bench_pixel_rows.py --scene demo-tiny --root ROOT [--rows no_adaptation ...]
        [--localiser tiny] [--translator cpu] [--inerf cpu]

Each row through ``baselines.registry.run_baseline`` (predictions under ``<scene>/predictions/``) and
``histscene.evaluation.evaluate``; writes MTE, MAE, recalls with bootstrap intervals, the iNeRF summary (how
many refinements lowered the grey loss, median move) and wall times to
benchmark/results/pixel_rows_<scene>.json, with the load average (a shared machine: not speed figures).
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
    ap.add_argument("--min-images", type=int, help="the translator's min_images (a scene smaller than the preset)")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    from baselines.registry import run_baseline
    from histscene.evaluation import evaluate
    from histscene.layout import SceneLayout, write_json

    layout = SceneLayout.of(args.scene, args.root)
    rows = {}
    load0 = os.getloadavg()[0]
    for name in args.rows:
        kw = {"preset": args.localiser}
        if not name.startswith("no_adaptation"):
            kw["translator_preset"] = args.translator
            if args.min_images is not None:
                kw["translator_overrides"] = {"min_images": args.min_images}
        if name.endswith("+inerf"):
            kw["inerf_preset"] = args.inerf
        t0 = time.perf_counter()
        out = run_baseline(name, layout, **kw)
        s = evaluate(out, root=layout.dir.parent, out_dir=layout.dir / "eval" / name)["scenes"][layout.name]
        meta = json.loads(out.read_text())["metadata"]
        rows[name] = {
            "wall_s": round(time.perf_counter() - t0, 1),
            "queries": s["queries"],
            "localised": s["localised"],
            "mte_m": s["mte"],
            "mae_deg": s["mae_deg"],
            "ci95": {"mte_m": s["ci95"]["mte"], "mae_deg": s["ci95"]["mae_deg"]},
            "recall_rotation": s["recall_rotation"],
            "recall_translation": s["recall_translation"],
            "truth": s["truth"],
            "translator": meta.get("translator"),
            "inerf": {k: v for k, v in meta.get("inerf", {}).items() if k != "per_query"} or None,
            "inerf_seconds_per_query": [r.get("seconds") for r in meta.get("inerf", {}).get("per_query", {}).values()],
        }
        print(name, rows[name], flush=True)
    results = {
        "what": f"Table 2 rows on {args.scene} (localiser {args.localiser}, translator {args.translator}, "
        f"iNeRF {args.inerf}); MTE metres, MAE degrees, 95 % bootstrap intervals",
        "rows": rows,
        "load_average_1min": {"start": round(load0, 2), "end": round(os.getloadavg()[0], 2)},
    }
    out = args.out or RESULTS / f"pixel_rows_{args.scene}.json"
    write_json(out, results)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
