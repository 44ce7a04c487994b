"""Register-stage settings side by side on one built scene: what each costs and what it registers.

    python benchmark/bench_register_candidates.py --scene-dir ROOT/demo --tag demo [--candidates every grow6]

``--scene-dir`` is a scene folder built at least through ``align`` (``histscene build``). Each candidate is a set of
``[build]`` settings (``CANDIDATES`` below) applied to a copy of that folder's resolved config. For each, in turn
and in a fresh process, the copy runs ``histscene build CONFIG --only register filter validate split audit
--overwrite`` from a cold learned-feature cache, so the contemporary frames' ALIKED extraction is timed too. Per
candidate: the stages' wall seconds, the register stage's parts (SIFT photos, learned photos, their LightGlue
pairs, the joint step), photos registered and jointly, photos with ≥ 30 PnP inliers (registered or refused), and
on a scene with exact truth (the demo) the false registrations and the audit's errors (ENU, metres and degrees).
The candidates run one after another on the same machine, so their ratios hold; the load average is recorded.
Writes ``benchmark/results/register_candidates_<tag>.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from bench_build import stage_times  # noqa: E402

from histscene.config import dump_toml, load_config  # noqa: E402

RESULTS = Path(__file__).parent / "results"
STAGES = ("register", "filter", "validate", "split", "audit")
# left out of the copies: what the stages rerun here write, and what they do not read
SKIP = ("registration", "validation", "targets", "gt", "neural", "features", "review")

# name -> {dotted [build] key: value}
# the settings before the learned path grew from covisible frames and stopped at enough of them
EVERY = {
    "register.learned.covisible_after": 3,
    "register.learned.covisible_rounds": 1,
    "register.learned.enough_frames": 0,
}
GROW = {
    "register.learned.covisible_after": 1,
    "register.learned.covisible_rounds": 4,
    "register.learned.enough_frames": 6,
}
CANDIDATES: dict[str, dict] = {
    "every": EVERY,
    "grow6": GROW,  # the defaults
    "kp1024": {**EVERY, "register.learned.max_keypoints": 1024},
    "grow6-kp1024": {**GROW, "register.learned.max_keypoints": 1024},
    "grow6-joint4": {**GROW, "register.joint.pairs_per_photo": 4},
    "grow4": {**GROW, "register.learned.enough_frames": 4},
}  # fmt: skip


def with_settings(cfg, settings: dict):
    """``cfg`` (a SceneConfig) with ``settings`` ({"register.learned.top_k": 5, ...} under ``[build]``) applied."""

    def put(obj, keys: list[str], value):
        if len(keys) == 1:
            if keys[0] not in {f.name for f in dataclasses.fields(obj)}:
                raise KeyError(f"{type(obj).__name__} has no setting {keys[0]!r}")
            return dataclasses.replace(obj, **{keys[0]: value})
        return dataclasses.replace(obj, **{keys[0]: put(getattr(obj, keys[0]), keys[1:], value)})

    build = cfg.build
    for key, value in settings.items():
        build = put(build, key.split("."), value)
    return dataclasses.replace(cfg, build=build)


def copy_scene(src: Path, dst: Path) -> None:
    def ignore(folder: str, names: list[str]) -> list[str]:
        top = Path(folder) == src
        return [n for n in names if (top and n in SKIP) or n == "learned_features"]  # the feature cache, anywhere

    shutil.copytree(src, dst, ignore=ignore)
    for marker in (dst / "stages").glob("*.done.json"):
        if json.loads(marker.read_text()).get("stage") in STAGES:
            marker.unlink()


def records(scene_dir: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((scene_dir / "registration" / "work").glob("*.json"))]


def register_parts(scene_dir: Path) -> dict:
    """The register stage's parts from a built scene folder: seconds of the SIFT and the learned photos (with the
    learned photos' LightGlue pairs), the joint step, photos registered (and jointly), photos with ≥ 30 PnP
    inliers (registered or refused)."""
    report = json.loads((scene_dir / "registration" / "report.json").read_text())
    joint_path = scene_dir / "registration" / "joint.json"
    joint = json.loads(joint_path.read_text()) if joint_path.exists() else {}
    recs = [r for r in records(scene_dir) if "seconds" in r]
    by = {}
    for kind in ("sift", "aliked-lightglue"):
        rs = [r for r in recs if r.get("features") == kind]
        by[kind] = {
            "photos": len(rs),
            "seconds_total": round(sum(r["seconds"] for r in rs), 1),
            "seconds_per_photo_median": round(statistics.median(r["seconds"] for r in rs), 2) if rs else None,
        }
        if kind == "aliked-lightglue" and rs:
            by[kind]["lightglue_pairs_per_photo_median"] = statistics.median(r.get("matched_frames") or 0 for r in rs)
    return {
        "register_parts_s": {
            "photos_by_features": by,
            "joint": round(joint.get("seconds", 0.0), 1),
            "joint_lightglue": round(joint.get("match_seconds", 0.0), 1),
        },
        "registered": report["registered"],
        "jointly": report.get("jointly", 0),
        "registered_by_features": report.get("registered_by_features"),
        "registered_by_tier": report.get("registered_by_tier"),
        "photos_30_inliers_or_more": sum(1 for r in recs if (r.get("num_inliers") or 0) >= 30),
    }


def summarise(scene_dir: Path, wall: float) -> dict:
    stages = {k: round(v["seconds"], 1) for k, v in stage_times(scene_dir).items() if k in STAGES}
    out = {"wall_s": round(wall, 1), "stage_seconds": stages, **register_parts(scene_dir)}
    audit_path = scene_dir / "audit.json"
    if audit_path.exists():
        h = json.loads(audit_path.read_text()).get("historic", {})
        if "false_registrations" in h:
            out["truth"] = {
                "frame": "ENU (metres), after the GPS alignment",
                "false_registrations": h["false_registrations"],
                "errors_enu": h.get("errors_enu"),
                "by_kind": h.get("by_kind"),
            }
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene-dir", type=Path, required=True)
    ap.add_argument("--tag", required=True)
    ap.add_argument("--candidates", nargs="+", default=list(CANDIDATES), choices=list(CANDIDATES))
    ap.add_argument("--merge", action="store_true", help="add to the results file's candidates instead of replacing")
    ap.add_argument("--keep", type=Path, help="build the copies here and keep them (default: a temporary folder)")
    args = ap.parse_args()
    base = load_config(args.scene_dir / "config.toml")
    work = args.keep or Path(tempfile.mkdtemp(prefix="histscene-candidates-"))
    out_path = RESULTS / f"register_candidates_{args.tag}.json"
    result = {
        "scene_dir": str(args.scene_dir),
        "command": "histscene build CONFIG --only register filter validate split audit --overwrite (cold caches)",
        "machine": f"{os.uname().machine}, {os.cpu_count()} cores",
        "candidates": {},
    }
    if args.merge and out_path.exists():
        result["candidates"] = json.loads(out_path.read_text())["candidates"]
    try:
        for name in args.candidates:
            root = work / name
            if root.exists():
                shutil.rmtree(root)
            dst = root / base.name
            copy_scene(args.scene_dir, dst)
            cfg = with_settings(base, CANDIDATES[name])
            config = root / f"{base.name}.toml"
            config.write_text(dump_toml(cfg))
            cmd = [sys.executable, "-m", "histscene.cli", "build", str(config), "--root", str(root), "--only",
                   *STAGES, "--overwrite"]  # fmt: skip
            load = os.getloadavg()
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
            wall = time.perf_counter() - t0
            entry = {"settings": CANDIDATES[name], "load_average_before_after": [list(load), list(os.getloadavg())]}
            entry.update(summarise(dst, wall))
            result["candidates"][name] = entry
            print(name, json.dumps({k: entry[k] for k in ("wall_s", "stage_seconds", "registered", "jointly")}))
            RESULTS.mkdir(exist_ok=True)
            out_path.write_text(json.dumps(result, indent=2) + "\n")
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    print(f"wrote {out_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
