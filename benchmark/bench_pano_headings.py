"""Where do a panorama scene's heading-less frames look? Homographies to their same-panorama siblings.

Usage (DIR a scene folder after ``reconstruct``, whose ``sfm/database.db`` holds the panorama pairs)::

    python benchmark/bench_pano_headings.py --tag montbenon /tmp/b/montbenon

For every contemporary frame without a numeric heading (none, or a range such as ``225:270``) and every
sibling of the same panorama that has one, with at least 30 verified matches: the homography refitted from
those matches (RANSAC, 3 px), the focal length that makes it closest to a pure rotation (the sibling keeps its
focal prior; principal points at the image centres), and the frame's heading (degrees from north, clockwise)
and pitch (degrees, up positive) implied by the sibling's recorded heading as a level camera. Siblings that
agree with each other and with the recorded range mean the range can be trusted; siblings that disagree mean
the frames are not level or not at their recorded headings. Writes
``benchmark/results/pano_headings_<tag>.json``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap
from scipy.optimize import minimize_scalar

from histscene.build.pano_rotations import nearest_rotation, pair_homography
from histscene.build.rigs import cam_from_enu_heading, heading_ranges, pano_groups
from histscene.layout import SceneLayout, write_json

RESULTS = Path(__file__).parent / "results"
MIN_MATCHES = 30


def _intrinsics(f: float, width: int, height: int) -> np.ndarray:
    return np.array([[f, 0, width / 2.0], [0, f, height / 2.0], [0, 0, 1.0]])


def rotation_from_homography(h: np.ndarray, k_sibling: np.ndarray, size: tuple[int, int], f_sibling: float):
    """(cam_sibling_from_cam_frame (3, 3), the frame's focal px, defect) for ``h`` mapping frame px -> sibling px."""
    w, hgt = size

    def cost(f: float) -> float:
        return nearest_rotation(np.linalg.inv(k_sibling) @ h @ _intrinsics(f, w, hgt))[1] - 1  # 0: a rotation

    best = minimize_scalar(cost, bounds=(0.3 * f_sibling, 4 * f_sibling), method="bounded")
    r, _ = nearest_rotation(np.linalg.inv(k_sibling) @ h @ _intrinsics(best.x, w, hgt))
    return r, float(best.x), float(best.fun)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tag", required=True, help="results file suffix")
    ap.add_argument("scene_dir", type=Path)
    args = ap.parse_args()
    layout = SceneLayout(args.scene_dir)
    manifest = pd.read_parquet(layout.manifest("contemporary"))
    groups, ranges = pano_groups(manifest), heading_ranges(manifest)
    known = {p: h for p, h in zip(manifest["path"], manifest["compass_deg"], strict=True) if np.isfinite(h)}
    db = pycolmap.Database.open(layout.database)
    frames = {}
    try:
        images = {im.name: im for im in db.read_all_images()}
        for path in sorted(p for p in manifest["path"] if p not in known and p in images):
            rows = []
            for sib in sorted(p for p in known if groups.get(p) is not None and groups.get(p) == groups.get(path)):
                a, b = images[path], images[sib]
                if not db.exists_two_view_geometry(a.image_id, b.image_id):
                    continue
                matches = np.asarray(db.read_two_view_geometry(a.image_id, b.image_id).inlier_matches)
                if len(matches) < MIN_MATCHES:
                    continue
                h, inliers = pair_homography(db, a, b, matches)
                if h is None:
                    continue
                cam_a, cam_b = db.read_camera(a.camera_id), db.read_camera(b.camera_id)
                f_b = float(cam_b.focal_length)
                k_b = _intrinsics(f_b, cam_b.width, cam_b.height)
                sib_from_frame, f_a, defect = rotation_from_homography(h, k_b, (cam_a.width, cam_a.height), f_b)
                frame_from_enu = sib_from_frame.T @ cam_from_enu_heading(known[sib])
                axis = frame_from_enu[2]  # the optical axis in ENU
                rows.append(
                    {
                        "sibling": Path(sib).name,
                        "sibling_heading_deg": known[sib],
                        "homography_inliers": inliers,
                        "focal_px": round(f_a, 1),
                        "sibling_focal_px": round(f_b, 1),
                        "rotation_defect": round(defect, 4),
                        "heading_deg": round(float(np.degrees(np.arctan2(axis[0], axis[1])) % 360), 1),
                        "pitch_deg": round(float(np.degrees(np.arcsin(axis[2]))), 1),
                    }
                )
            rows.sort(key=lambda r: -r["homography_inliers"])
            frames[Path(path).name] = {"recorded_range_deg": ranges.get(path), "siblings": rows}
    finally:
        db.close()
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / f"pano_headings_{args.tag}.json"
    write_json(
        out,
        {
            "scene": str(args.scene_dir),
            "convention": "heading: degrees clockwise from north (ENU +y); pitch: degrees, optical axis up positive",
            "frames": frames,
        },
    )
    best = [f["siblings"][0] for f in frames.values() if f["siblings"]]
    print(f"{len(frames)} heading-less frames, {len(best)} with a sibling of ≥ {MIN_MATCHES} matches; wrote {out}")


if __name__ == "__main__":
    main()
