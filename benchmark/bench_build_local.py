"""Time a whole `histscene build` of your own photos (local source) from scratch: wall clock, each stage's time and
peak memory, the reconstruct stage's parts, and what the build produced. Writes
``benchmark/results/build_local_<tag>.json``.

    python benchmark/bench_build_local.py --tag montbenon --contemporary DIR --historic DIR --gps FILE.csv
    python benchmark/bench_build_local.py --tag montbenon-learned ... --features aliked-lightglue

The build runs in a fresh temporary root (``--keep ROOT`` to keep it), as a separate process, so its time is
what a user waits. Run it on an otherwise idle machine: the figures say how many cores it had.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from bench_register_candidates import register_parts  # noqa: E402

RESULTS = Path(__file__).parent / "results"
STAGES = ("ingest", "reconstruct", "align", "register", "filter", "validate", "split", "audit")


def collect(scene_dir: Path) -> dict:
    """Per-stage seconds and peak RSS from the stage markers, and the build's main outputs."""
    stages = {}
    for stage in STAGES:
        marker = scene_dir / "stages" / f"{stage}.done.json"
        if marker.exists():
            m = json.loads(marker.read_text())
            stages[stage] = {"seconds": m.get("seconds"), "peak_rss_mb": m.get("peak_rss_mb")}
    out: dict = {"stages": stages}
    recon_path = scene_dir / "sfm" / "reconstruct.json"
    if recon_path.exists():
        recon = json.loads(recon_path.read_text())
        known = recon.get("known_poses") or {}
        out["reconstruct"] = {
            "images": recon.get("images"),
            "registered": recon.get("registered"),
            "points3D": recon.get("points3D"),
            "features": recon.get("features"),
            "seconds": recon.get("seconds"),  # extract / match / map
            "guided_matching": known.get("guided_matching"),
            "learned_matching": {
                k: v for k, v in (recon.get("learned_matching") or {}).items() if k in ("extract_s", "match_s")
            },
            "rotations_from_homographies": (recon.get("rigs") or {}).get("rotations_from_homographies"),
        }
    align_path = scene_dir / "alignment.json"
    if align_path.exists():
        align = json.loads(align_path.read_text())
        out["alignment_enu"] = {
            "inliers": align.get("inliers"),
            "of": align.get("registered_images"),
            "residual_horizontal_m": align.get("residual_horizontal_m"),
        }
    report = scene_dir / "registration" / "report.json"
    if report.exists():
        r = json.loads(report.read_text())
        out["register"] = {k: r.get(k) for k in ("historic", "registered", "refused_by_acceptance_rule", "features")}
        out["register"].update(register_parts(scene_dir))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tag", required=True, help="results file suffix (also the scene name)")
    ap.add_argument("--contemporary", type=Path, required=True)
    ap.add_argument("--historic", type=Path, required=True)
    ap.add_argument("--gps", type=Path, required=True)
    ap.add_argument("--features", default=None, help="passed to histscene build --features (default: the scene's)")
    ap.add_argument("--keep", type=Path, help="build into this root and keep it (default: a temporary folder)")
    args = ap.parse_args()
    name = args.tag.replace("_", "-")
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        cmd = [sys.executable, "-m", "histscene.cli", "build", name, "--root", str(root)]
        cmd += ["--contemporary", str(args.contemporary), "--historic", str(args.historic), "--gps", str(args.gps)]
        if args.features:
            cmd += ["--features", args.features]
        load_before = os.getloadavg()
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True)
        wall = time.perf_counter() - t0
        load_after = os.getloadavg()
        result = {
            "command": " ".join(["histscene", *cmd[3:]]).replace(str(root), "ROOT"),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores",
            "load_average_before_after": [list(load_before), list(load_after)],
            "wall_s": round(wall, 1),
            **collect(root / name),
        }
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / f"build_local_{args.tag}.json"
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"{name}: {wall:.0f} s wall clock; wrote {out}")


if __name__ == "__main__":
    main()
