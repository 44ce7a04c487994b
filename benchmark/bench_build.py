"""Measure `histscene build` on a demo preset: per-stage wall time and peak memory, the audit, and the naive
registration for comparison. Writes benchmark/results/build_<scene>.json.

    python benchmark/bench_build.py            # the default demo (target: ≤ 120 s end to end on 2 cores)
    python benchmark/bench_build.py --scene demo-tiny
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results"


def run_build(scene: str, root: Path, *extra: str) -> float:
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "histscene.cli", "build", scene, "--root", str(root), *extra]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def stage_times(scene_dir: Path) -> dict:
    out = {}
    for marker in sorted((scene_dir / "stages").glob("*.done.json")):
        m = json.loads(marker.read_text())
        out[m["stage"]] = {"seconds": m["seconds"], "peak_rss_mb": m["peak_rss_mb"]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="demo")
    ap.add_argument("--keep", type=Path, help="build into this root and keep it (default: a temporary folder)")
    ap.add_argument(
        "--rerun", nargs="+", metavar="STAGE",
        help="with --keep ROOT of an earlier run of this script: rerun only these stages (--overwrite --only) and "
        "keep the others' times from their markers; the results say which stages reran",
    )  # fmt: skip
    args = ap.parse_args()
    if args.rerun and not args.keep:
        ap.error("--rerun needs --keep ROOT (the folder of the earlier build)")
    tmp = Path(tempfile.mkdtemp(prefix="histscene-bench-"))
    root = args.keep or tmp
    try:
        load_before = os.getloadavg()
        wall = run_build(args.scene, root, "--overwrite", *(["--only", *args.rerun] if args.rerun else []))
        load_after = os.getloadavg()
        scene_dir = root / json.loads((root / args.scene / "stats.json").read_text())["scene"]
        stages = stage_times(scene_dir)
        reran: list[str] = []
        if args.rerun:  # the build's time: every stage's latest run
            wall = sum(v["seconds"] for v in stages.values())
            # the stages rerun in this root since its build (a rerun stage drops the later stages' markers, so a
            # second --rerun may be needed for them), kept in the root
            book = root / "bench_build_reran.json"
            earlier = json.loads(book.read_text()) if book.exists() else []
            reran = [s for s in stages if s in set(earlier) | set(args.rerun)]
            book.write_text(json.dumps(reran))
        audit = json.loads((scene_dir / "audit.json").read_text()) if (scene_dir / "audit.json").exists() else {}
        # the plain pipeline, on a copy of the same scene (same model), for the registration comparison
        naive_root = tmp / "naive"
        shutil.copytree(scene_dir, naive_root / scene_dir.name)
        run_build(args.scene, naive_root, "--naive", "--only", "register", "split", "audit")
        naive_audit = json.loads((naive_root / scene_dir.name / "audit.json").read_text())
        result = {
            "command": f"histscene build {args.scene} --overwrite",
            "reran_stages": reran,
            "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, shared 2-core VM",
            "load_average_before_after": [list(load_before), list(load_after)],
            "wall_s": round(wall, 1),
            "features": {
                stage: json.loads(report.read_text()).get("features_choice")
                for stage, report in (
                    ("register", scene_dir / "registration" / "report.json"),
                    ("reconstruct", scene_dir / "sfm" / "reconstruct.json"),
                )
                if report.exists()
            },
            "registered_by_features": json.loads((scene_dir / "registration" / "report.json").read_text()).get(
                "registered_by_features"
            ),
            "stages": stages,
            "audit": {k: v for k, v in audit.items() if k != "historic"}
            | {"historic": {k: v for k, v in audit.get("historic", {}).items() if k != "per_image"}},
            "naive_registration": {
                "registered": naive_audit["historic"]["registered"],
                "registered_seeing_landmark": naive_audit["historic"]["registered_seeing_landmark"],
                "see_landmark": naive_audit["historic"]["see_landmark"],
                "errors_enu": naive_audit["historic"]["errors_enu"],
                "false_registrations": naive_audit["historic"]["false_registrations"]["count"],
            },
        }
        RESULTS.mkdir(exist_ok=True)
        out = RESULTS / f"build_{args.scene}.json"
        out.write_text(json.dumps(result, indent=2) + "\n")
        h = result["audit"].get("historic", {})
        print(
            f"wall {wall:.1f} s; historic registered {h.get('registered_seeing_landmark')}/{h.get('see_landmark')} "
            f"(naive: {result['naive_registration']['registered_seeing_landmark']}); written {out}"
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
