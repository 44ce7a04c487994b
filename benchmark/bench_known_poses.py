"""Known-pose reconstructions side by side: frames in the model, and whether heading-range frames face their range.

Usage (each DIR a scene folder whose reconstruct stage ran with ``mapper = known_poses``, e.g. copies of one
matched database rebuilt with ``--only ingest reconstruct --overwrite`` and ``reuse_matches = true``)::

    python benchmark/bench_known_poses.py --tag montbenon_heading_ranges LABEL=DIR [LABEL=DIR ...]

Per scene: registered frames, points, reprojection error, the known-pose diagnostics of ``sfm/reconstruct.json``
and, for every registered frame whose source gives a heading *range* (``extra.heading_range_deg``; for older
manifests without it, the GPS CSV named by ``--gps``), its solved heading (ENU, degrees clockwise from north)
and whether it lies in that range: a frame cut from a panorama between 225° and 270° that faces 72° is wrong,
whatever its inlier count. Writes ``benchmark/results/reconstruct_<tag>.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pandas as pd

from histscene.build.rigs import heading_in_range, heading_of, heading_ranges
from histscene.io import load_model
from histscene.layout import SceneLayout, read_json, write_json
from histscene.sources.local import heading_range

RESULTS = Path(__file__).parent / "results"


def range_frames(scene_dir: Path, gps_csv: Path | None) -> list[dict]:
    layout = SceneLayout(scene_dir)
    manifest = pd.read_parquet(layout.manifest("contemporary"))
    ranges = heading_ranges(manifest)
    if not ranges and gps_csv is not None:  # a manifest ingested before the ranges were kept
        gps = pd.read_csv(gps_csv)
        by_file = {str(r.image): heading_range(str(r.heading_deg)) for r in gps.itertuples()}
        ranges = {p: tuple(by_file[Path(p).name.split("local-")[-1]]) for p in manifest["path"]
                  if by_file.get(Path(p).name.split("local-")[-1])}  # fmt: skip
    model = load_model(layout, frame="model")
    out = []
    for image in model.images.values():
        if image.has_pose and image.name in ranges:
            heading = heading_of(image.cam_from_world().rotation.matrix())
            out.append(
                {
                    "image": image.name,
                    "range_deg": list(ranges[image.name]),
                    "heading_deg": round(heading, 1),
                    "faces_its_range": heading_in_range(heading, ranges[image.name], 0.0),
                }
            )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tag", required=True, help="results file suffix")
    ap.add_argument("--gps", type=Path, help="GPS CSV with heading ranges, for manifests without them")
    ap.add_argument("scenes", nargs="+", metavar="LABEL=DIR")
    args = ap.parse_args()
    rows = {}
    for item in args.scenes:
        label, _, folder = item.partition("=")
        scene_dir = Path(folder)
        rec = read_json(SceneLayout(scene_dir).sfm_dir / "reconstruct.json")
        frames = range_frames(scene_dir, args.gps)
        cfg_text = (scene_dir / "config.toml").read_text() if (scene_dir / "config.toml").exists() else ""
        rows[label] = {
            "scene_dir": str(scene_dir),
            "registered": rec["registered"],
            "images": rec["images"],
            "models": rec["models"],
            "points3D": rec["points3D"],
            "mean_reprojection_error_px": rec["mean_reprojection_error_px"],
            "known_poses": {k: v for k, v in rec.get("known_poses", {}).items() if k != "rounds"},
            "map_seconds": rec.get("seconds", {}).get("map_s"),
            "range_frames_registered": len(frames),
            "range_frames_facing_their_range": sum(f["faces_its_range"] for f in frames),
            "range_frames": frames,
            "config_lines": [ln for ln in cfg_text.splitlines() if ln.startswith("known_pose_")],
        }
        print(
            f"{label}: {rec['registered']}/{rec['images']} frames, {rec['points3D']} points; heading-range frames "
            f"registered {len(frames)}, facing their range {rows[label]['range_frames_facing_their_range']}"
        )
    RESULTS.mkdir(parents=True, exist_ok=True)
    write_json(RESULTS / f"reconstruct_{args.tag}.json", {"units": "degrees clockwise from north, ENU", **rows})
    print(json.dumps({k: v["registered"] for k, v in rows.items()}))


if __name__ == "__main__":
    main()
