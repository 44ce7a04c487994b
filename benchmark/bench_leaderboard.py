"""Publish the demo's leaderboard and Table 3 from a built demo scene, and keep their figures as results files.

    histscene build demo --root ROOT                       # or: python benchmark/bench_build.py --keep ROOT
    python benchmark/bench_leaderboard.py --root ROOT [--only sift_pnp retrieval no_adaptation histrenerf]
        [--backbones classical-patch efficientnet-lite0 [--backbone-only no_adaptation histrenerf]]

runs ``histscene baseline publish demo --split test --out leaderboards`` (every baseline the scene has the inputs
for, or those of ``--only``, scored against the exact demo poses; the neural ones need ``histscene neural demo``)
once per backbone of ``--backbones``: the first publish runs every baseline, each later one the neural baselines
on that backbone (or those of ``--backbone-only``), their rows named ``<baseline>@<backbone>``. Without ``--only``
the rows of an earlier leaderboard (``<out>/summaries/``) are removed first. Then ``histscene table3 demo --out
leaderboards``, and it writes benchmark/results/leaderboard_demo.json (per row: queries, localised, MTE in metres,
MAE in degrees) and benchmark/results/table3_demo.json (Table 3's row: the diagnostics' means, modern vs
historic). The README's measured figures are generated from these files by ``python tools/readme_figures.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmark" / "results"


def histscene(*args: str) -> float:
    """Run one histscene command; its wall time (s)."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "histscene.cli", *args], check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def leaderboard_figures(out: Path, scene: str) -> dict:
    """Per baseline, the figures of the leaderboard's MTE / MAE table, read from ``out/summaries/*/summary.json``."""
    methods = {}
    for path in sorted((out / "summaries").glob("*/summary.json")):
        s = json.loads(path.read_text())
        sc = s["scenes"][scene]
        methods[s["method"]] = {
            "queries": sc["queries"],
            "localised": sc["localised"],
            "coverage_pct": 100 * sc["coverage"],
            "mte_m": sc["mte"],
            "mae_deg": sc["mae_deg"],
            "median_te_m": sc["median_te"],
            "median_ae_deg": sc["median_ae_deg"],
            "translation_units": sc["translation_units"],
            "dataset_version": sc["dataset_version"],
            "truth": sc["truth"],  # exact (the demo's true poses) or pipeline (the build's registration)
            "circular": sc["circular"],  # the ground-truth pipeline scored on its own truth
            "summary": str(path.resolve().relative_to(REPO) if path.resolve().is_relative_to(REPO) else path),
        }
    return methods


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", required=True, type=Path, help="parent folder of the built demo scene")
    ap.add_argument("--scene", default="demo")
    ap.add_argument("--out", type=Path, default=REPO / "leaderboards", help="leaderboard folder")
    ap.add_argument("--only", nargs="+", metavar="NAME", help="these baselines only (publish --only)")
    ap.add_argument(
        "--backbones", nargs="+", default=["classical-patch"], metavar="B",
        help="patch backbones of the neural baselines, one publish each (the first: the baselines' default)",
    )  # fmt: skip
    ap.add_argument("--backbone-only", nargs="+", metavar="NAME", help="the baselines of the later backbones")
    args = ap.parse_args()
    from baselines.registry import DEFAULT_BACKBONE

    root, split = str(args.root), "test"
    load_before = os.getloadavg()[0]  # as given: the summaries record the ground truth's path
    only = ["--only", *args.only] if args.only else []
    commands, publish_s = [], {}
    if not args.only and (args.out / "summaries").is_dir():  # a whole new leaderboard: no row of an earlier one
        shutil.rmtree(args.out / "summaries")
    for i, backbone in enumerate(args.backbones):
        later = ["--backbone", backbone, *(["--only", *args.backbone_only] if args.backbone_only else [])]
        extra = [*only, *(["--backbone", backbone] if backbone != DEFAULT_BACKBONE else [])] if i == 0 else later
        publish_s[backbone] = round(histscene("baseline", "publish", args.scene, "--root", root, "--split", split,
                                              "--out", str(args.out), *extra), 1)  # fmt: skip
        commands.append(f"histscene baseline publish {args.scene} --split {split} --out leaderboards {' '.join(extra)}")
    histscene("table3", args.scene, "--root", root, "--out", str(args.out))
    from histscene.layout import SceneLayout
    from histscene.review.table3 import table3_rows

    board = {
        "commands": [c.strip() for c in commands],
        "scene": args.scene,
        "split": split,
        "units": "MTE: mean camera-centre distance (m, ENU) over localised queries; MAE: mean rotation error (°)",
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, load average {load_before:.1f} at the start and "
        f"{os.getloadavg()[0]:.1f} at the end",
        "publish_seconds": publish_s,  # per backbone
        "methods": leaderboard_figures(args.out, args.scene),
    }
    (row,) = table3_rows([SceneLayout.of(args.scene, root)])
    table3 = {
        "command": f"histscene table3 {args.scene} --out leaderboards",
        "what": "means over the images with a score of gradient NCC, Edge F1 and grey SSIM at the registered poses",
        "rows": [row],
    }
    RESULTS.mkdir(exist_ok=True)
    for name, data in ((f"leaderboard_{args.scene}.json", board), (f"table3_{args.scene}.json", table3)):
        (RESULTS / name).write_text(json.dumps(data, indent=2) + "\n")
    n = ", ".join(f"{m} {v['mte_m']:.3f} m / {v['mae_deg']:.1f}°" for m, v in board["methods"].items())
    print(f"{n}; Table 3 n (M/H) {row['n_contemporary']}/{row['n_historic']}; written to {RESULTS}")


if __name__ == "__main__":
    main()
